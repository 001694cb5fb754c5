"""A finished run's record, small enough for git: what the figure, the anchors and the cost
report read, without the checkpoint.

    python -m policies archive --runs runs/figure --to results/figure --episodes 10000

``runs/`` stays on the machine that trained it, and these machines get replaced between
sessions: twice a whole set of runs at the sources' budget went with one. So each run that has
done all its iterations is recorded under ``results/`` (same ``ENV/METHOD/seedK`` layout, so
``scalecomm figure --runs results/...`` and ``scalecomm anchors --runs results/...`` read it as
they read ``runs/``):

- ``config.yaml`` as trained;
- ``progress.csv`` cut to its evaluation rows and its last row (a run of 1,500 learning steps
  logs about 550 KB; its 31 evaluation rows about 12 KB), which is all the figure's curves and
  final scores use;
- a grid benchmark's ``final_eval.json``: the final policy's scores on the run's held-out
  episodes, with every peer masked too for a method that sends
  (:func:`policies.figure.message_worth`), and on ``--episodes`` more, computed here from the
  checkpoint before it is left behind;
- a warehouse run's ``held_out_kpis.json``: its KPIs on every held-out world its throughput
  table played (:func:`policies.evaluate_policy.held_out_kpis`; a run no table has evaluated
  yet is left out), so ``scalecomm eval --runs results/...`` makes the table again;
- the root's own small files (``table.*``, ``reference_kpis.json``; ``timing.csv`` gains the
  rows of each machine's grid);
- ``archive.json``: the run's CPU seconds over every session (the thinned ``progress.csv`` no
  longer sums to them), its learning steps, the code revisions that trained it, the hash of
  the Phase I weights it started from, and where and when it was archived.

A run still training is left out (without its checkpoint it could not go on), and a run
already archived at the same iteration is not done again.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from policies.run_record import ARCHIVE_FILE, run_cpu_seconds, weights_sha256

KEPT_FILES = ("config.yaml", "phase1_losses.csv", "rule_eval.json")
"""Copied as they are (a Phase I loss curve is one row per SSL epoch: small; the rule's cached
scores, :data:`policies.anchors.RULE_EVAL_FILE`, where `anchors` made them)."""


@dataclass
class Archived:
    """What :func:`archive` did with one run folder."""

    run: Path
    """The run's folder under the source root."""
    record: Path | None
    """Its record under the destination root (None when it was not archived)."""
    why: str
    """'archived', 'up to date', or why it was left out."""


def thin_rows(rows: list[dict]) -> list[dict]:
    """The rows that hold an evaluation (any ``eval/`` value), and the last row."""

    def evaluated(row: dict) -> bool:
        return any(k.startswith("eval/") and not math.isnan(v) for k, v in row.items())

    kept = [r for r in rows[:-1] if evaluated(r)]
    return kept + rows[-1:]


def run_folders(root: Path) -> list[Path]:
    """Every folder under ``root`` that a training wrote (it has a progress.csv and a
    config.yaml), in path order."""
    found = (p.parent for p in root.rglob("progress.csv"))
    return sorted(p for p in found if (p / "config.yaml").is_file())


ROOT_FILES = (".json", ".md", ".csv", ".png")
"""Files at a root's top level copied too (a table's ``table.*``, ``reference_kpis.json``, the
grid's ``timing.csv``), when no larger than :data:`ROOT_FILE_BYTES`."""
ROOT_FILE_BYTES = 512 * 1024


def _scores(run: Path, config: dict, episodes: list[int]) -> str:
    """Cache the final policy's scores in the run's folder before its checkpoint is left
    behind; '' when done, else why the run cannot be recorded."""
    from sim_world.marl import BENCHMARKS

    if config.get("env") in BENCHMARKS:  # a grid benchmark: the figure's and anchors' scores
        from policies.figure import checkpoint_score, message_worth

        checkpoint_score(run)
        message_worth(run)
        for n in episodes:
            checkpoint_score(run, n)
        return ""
    from policies.evaluate_policy import HELD_OUT_FILE

    if not (run / HELD_OUT_FILE).is_file():  # the warehouse: what its table evaluated
        return "no held-out evaluation yet (make its table first: bench/ppo_table.py)"
    return ""


def archive_run(run: Path, record: Path, episodes: list[int]) -> str:
    """Write ``run``'s record to ``record`` (see the module docstring); returns what happened."""
    import yaml

    from policies.checkpoint import load_checkpoint
    from policies.evaluate_policy import HELD_OUT_FILE
    from policies.figure import FINAL_EVAL_FILE, run_history
    from policies.learning_curves import read_csv, write_csv

    config = yaml.safe_load((run / "config.yaml").read_text()) or {}
    if "iterations" not in config:
        return "not a training run (its config.yaml has no iterations)"
    history = run_history(run / "progress.csv")
    ckpt_path = run / "checkpoint.pt"
    if not history.finished:
        return "still training"
    if not ckpt_path.is_file():
        return "no checkpoint.pt (its final policy cannot be scored)"
    same_place = record / "config.yaml"
    if same_place.is_file() and same_place.read_text() != (run / "config.yaml").read_text():
        return f"left out: {record} records a run of another config"
    ckpt = load_checkpoint(ckpt_path)
    iteration = int(ckpt["iteration"])
    scored = [name for name in (FINAL_EVAL_FILE, HELD_OUT_FILE) if (run / name).is_file()]
    kept = record / ARCHIVE_FILE
    if kept.is_file() and json.loads(kept.read_text()).get("iteration") == iteration:
        same = all((record / n).read_bytes() == (run / n).read_bytes() for n in scored
                   if (record / n).is_file())  # fmt: skip
        asked = json.loads((run / FINAL_EVAL_FILE).read_text())["scores"] if (
            FINAL_EVAL_FILE in scored) else {}  # fmt: skip
        if same and all(f"{n}/read" in asked for n in episodes):
            return "up to date"

    why = _scores(run, config, episodes)
    if why:
        return why
    record.mkdir(parents=True, exist_ok=True)
    for name in (*KEPT_FILES, FINAL_EVAL_FILE, HELD_OUT_FILE):
        if (run / name).is_file():
            shutil.copy2(run / name, record / name)
    write_csv(thin_rows(read_csv(run / "progress.csv")), record / "progress.csv")
    cpu_s, complete = run_cpu_seconds(run)
    facts = {
        "iteration": iteration,
        "learning_steps": len(history),
        "cpu_s": round(cpu_s, 3),
        "cpu_s_complete": complete,
        "revisions": ckpt.get("revisions", []),
        "init_weights_sha256": weights_sha256(config.get("init_ckpt") or ""),
        "archived_from": str(run),
        "archived_at": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    partial = kept.with_name(kept.name + ".partial")
    partial.write_text(json.dumps(facts, indent=1) + "\n")
    partial.replace(kept)  # last: a record with archive.json is a whole one
    return "archived"


def recorded(record: Path, settings) -> bool:
    """Whether ``record`` is a finished run's record whose config has every (dotted key,
    value) of ``settings`` (:func:`policies.anchors.matches`): a grid that resumes on another
    machine skips the runs it already recorded, and trains those recorded with other
    settings."""
    import yaml

    from policies.anchors import matches

    if not (record / ARCHIVE_FILE).is_file():
        return False
    config = yaml.safe_load((record / "config.yaml").read_text()) or {}
    return matches(config, settings)


def _copy_root_file(path: Path, kept: Path) -> None:
    """A root file into the records: a CSV log (the grid's ``timing.csv``) gains the rows it
    lacks, since each machine's grid logged only its own runs; any other file is replaced (a
    table is made again from the records)."""
    if path.suffix != ".csv" or not kept.is_file():
        shutil.copy2(path, kept)
        return
    old, new = kept.read_text().splitlines(), path.read_text().splitlines()
    if old[:1] != new[:1]:  # another header: the newer file's format wins
        shutil.copy2(path, kept)
        return
    rows = old + [line for line in new[1:] if line not in set(old[1:])]
    kept.write_text("\n".join(rows) + "\n")


def _roots(root: str | Path, dest: str | Path) -> tuple[Path, Path]:
    """``root`` and ``dest`` checked, with the root's small files copied into ``dest``."""
    root, dest = Path(root), Path(dest)
    if not root.is_dir():
        raise ValueError(f"no run directory {root}")
    if dest.resolve() == root.resolve():
        raise ValueError("--to must not be the runs' own root")
    for path in sorted(root.iterdir()):
        if path.suffix in ROOT_FILES and path.is_file() and path.stat().st_size <= ROOT_FILE_BYTES:
            dest.mkdir(parents=True, exist_ok=True)
            _copy_root_file(path, dest / path.name)
    return root, dest


def _archived(run: Path, root: Path, dest: Path, episodes: list[int] | None) -> Archived:
    record = dest / run.relative_to(root)
    why = archive_run(run, record, list(episodes or []))
    return Archived(run, record if why in ("archived", "up to date") else None, why)


def archive(root: str | Path, dest: str | Path, episodes: list[int] | None = None
            ) -> list[Archived]:  # fmt: skip
    """Record every finished run under ``root`` in ``dest`` (same relative paths)."""
    root, dest = _roots(root, dest)
    return [_archived(run, root, dest, episodes) for run in run_folders(root)]


def archive_one(root: str | Path, dest: str | Path, run: str | Path,
                episodes: list[int] | None = None) -> Archived:  # fmt: skip
    """Record the run ``run`` (a folder under ``root``) in ``dest`` as :func:`archive` would,
    with the root's small files: what a grid calls as each run ends."""
    root, dest = _roots(root, dest)
    return _archived(Path(run), root, dest, episodes)
