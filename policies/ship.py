"""Ship the throughput table's best learned policy, if it beats the shipped one on worlds that
chose neither.

    scalecomm ship --runs runs/tables_medium --scenario decentralised --layout medium
    scalecomm ship --runs runs/tables_medium --scenario decentralised --layout medium --write

1. **The candidate** (chosen on the table's worlds): the learned row of ``<runs>/table.json``
   (what ``scalecomm eval --runs <runs> --out <runs>/table`` wrote; ``bench/ppo_table.py`` does)
   with the most held-out deliveries, and of its seeds the one with the most. Any method, with
   or without memory: the file a run wrote (``<runs>/<row>/<seed>/policy.pt``) is what the ROS
   agent runs.
2. **The test** (worlds neither was chosen on): the candidate and the shipped file (the one
   whose stored layout is the world's, :func:`policies.export.find_default_policy`, or
   ``--shipped``) on ``episodes`` fresh worlds from seed :data:`TEST_SEED`, as the agents run
   them, paired world by world with a 95 % Student t interval
   (:func:`sim_world.stats.paired_difference`). Choosing on the table's worlds and reporting
   there would favour the candidate by the luck of the choice; these worlds do not.
3. **The verdict**: "ship" only when the interval lies above zero; else "keep". With ``write``
   a "ship" replaces the shipped file (written beside it and renamed over it) and remakes its
   ONNX and numpy copies when it had them (:func:`policies.onnx_export.convert`).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from policies.evaluate_policy import EVAL_ONLY, evaluate_policy_file
from sim_world import WarehouseConfig
from sim_world.stats import paired_difference

REPO = Path(__file__).resolve().parents[1]
"""The repository: the verdict names files inside it relative to it."""

TEST_SEED = 20_000
"""First world seed of the test: after the table's worlds (10,000 + e) and before the training
worlds (from 10,000,000, :data:`policies.train_config.TRAIN_SEED_STRIDE`)."""


@dataclass
class Candidate:
    """The table's best learned run."""

    row: str
    """The table row (a key of :data:`policies.evaluate_policy.TABLE_ROWS`)."""
    seed: str
    """The run's seed folder, e.g. ``seed1``."""
    row_mean: float
    """The row's held-out deliveries in the table (mean over its seeds and worlds)."""
    seed_mean: float
    """This seed's held-out deliveries in the table."""
    path: str
    """Its policy file."""
    passed_over: tuple[str, ...] = ()
    """The row's seeds that scored higher in the table but have no policy file in the roots
    searched (their runs trained on another machine: a record keeps no policy file)."""


@dataclass
class Verdict:
    """What the test found."""

    candidate: Candidate
    shipped: str
    """The shipped file it was tested against."""
    worlds: int
    """Test worlds (seeds ``first_seed`` ..)."""
    first_seed: int
    candidate_mean: float
    """Deliveries per episode on the test worlds."""
    shipped_mean: float
    difference: float
    """Mean of candidate minus shipped, world by world, and its 95 % interval."""
    low: float
    high: float
    decision: str
    """"ship" (interval above zero) or "keep"."""
    written: bool = False
    """The candidate replaced the shipped file."""

    def line(self) -> str:
        c = self.candidate
        return (
            f"{self.decision}: {c.row}/{c.seed} ({c.path}) {self.candidate_mean:.2f} against "
            f"{self.shipped} {self.shipped_mean:.2f} deliveries on {self.worlds} fresh worlds "
            f"(seeds {self.first_seed}..{self.first_seed + self.worlds - 1}): "
            f"{self.difference:+.2f} ({self.low:+.2f} .. {self.high:+.2f})"
            + (", written" if self.written else "")
            + (
                f" (better seeds without a policy file here: {', '.join(c.passed_over)})"
                if c.passed_over
                else ""
            )
        )


def best_candidate(runs: Path, policies: Sequence[Path] = ()) -> Candidate:
    """The best learned row of ``runs/table.json`` and its best seed whose policy file
    (``<root>/<row>/<seed>/policy.pt``) is in one of ``policies`` (default: ``runs`` itself).
    A table made from records (``results/tables_*``: no policy files) is shipped with
    ``policies`` naming the runs root that trained them; a better seed of the row trained
    elsewhere is passed over and named. ValueError, one line, when there is no table, no
    learned row or no policy file of the row's seeds."""
    table = runs / "table.json"
    if not table.is_file():
        raise ValueError(
            f"{table} not found: write the table first (scalecomm eval --runs {runs} "
            f"--out {runs}/table)"
        )
    rows = [
        r
        for r in json.loads(table.read_text())["rows"]
        if r.get("learned") and r["key"] not in EVAL_ONLY and r.get("seed_means")
    ]
    if not rows:
        raise ValueError(f"{table} has no learned row with seeds")
    best = max(rows, key=lambda r: r["mean"])
    roots = [Path(root) for root in policies] or [runs]
    passed_over = []
    for seed in sorted(best["seed_means"], key=best["seed_means"].get, reverse=True):
        found = [root / best["key"] / seed / "policy.pt" for root in roots]
        path = next((f for f in found if f.is_file()), None)
        if path is not None:
            return Candidate(
                best["key"], seed, best["mean"], best["seed_means"][seed], str(path),
                tuple(passed_over),
            )  # fmt: skip
        passed_over.append(seed)
    where = ", ".join(str(root) for root in roots)
    raise ValueError(
        f"the table's best row {best['key']} has no policy file of any seed under {where} "
        "(a record keeps none: pass --policies with the runs root that trained them)"
    )


def portable(path: str | Path) -> str:
    """``path`` as a verdict keeps it: relative to :data:`REPO` when inside it (the verdict
    is committed under results/, and another clone has the repository elsewhere), else
    absolute (a runs root of the machine that trained it)."""
    try:
        return str(Path(path).resolve().relative_to(REPO))
    except ValueError:
        return str(Path(path).resolve())


def compare_with_shipped(
    candidate: Candidate,
    shipped: Path,
    world: WarehouseConfig,
    episodes: int = 20,
    first_seed: int = TEST_SEED,
) -> Verdict:
    """Both files on the same fresh worlds, paired (see the module docstring)."""
    ours = [
        k["deliveries"] for k in evaluate_policy_file(candidate.path, world, episodes, first_seed)
    ]
    theirs = [k["deliveries"] for k in evaluate_policy_file(shipped, world, episodes, first_seed)]
    mean, low, high = paired_difference(ours, theirs)
    return Verdict(
        candidate, str(shipped), episodes, first_seed, sum(ours) / episodes,
        sum(theirs) / episodes, mean, low, high, "ship" if low > 0 else "keep",
    )  # fmt: skip


def replace_shipped(candidate: Path, shipped: Path) -> None:
    """Put ``candidate`` in place of ``shipped`` (atomically: agents starting meanwhile read
    one whole file) and remake the ONNX / numpy copies it had beside it."""
    from policies.onnx_export import convert

    tmp = shipped.with_name(shipped.name + ".partial")
    shutil.copyfile(candidate, tmp)
    os.replace(tmp, shipped)
    onnx = shipped.with_name(shipped.name + ".onnx")
    if onnx.exists() or onnx.with_name(onnx.name + ".npz").exists():
        result = convert(shipped, onnx)
        if not result["ok"]:
            raise ValueError(
                f"{shipped} was replaced, but its ONNX copy failed: {result['reason']}"
            )


def ship(
    runs: Path,
    world: WarehouseConfig,
    shipped: Path | None = None,
    episodes: int = 20,
    first_seed: int = TEST_SEED,
    write: bool = False,
    policies: Sequence[Path] = (),
) -> Verdict:
    """Choose (the policy file from ``policies``, see :func:`best_candidate`), test and (with
    ``write``, on "ship") replace; the verdict goes to ``runs/ship.json`` too."""
    from policies.export import find_default_policy
    from sim_world import Warehouse

    candidate = best_candidate(runs, policies)
    if shipped is None:
        shipped = find_default_policy(Warehouse(world).obs_layout, world.layout).path
    verdict = compare_with_shipped(candidate, Path(shipped), world, episodes, first_seed)
    if write and verdict.decision == "ship":
        replace_shipped(Path(candidate.path), Path(shipped))
        verdict.written = True
    record = asdict(verdict)
    record["shipped"] = portable(verdict.shipped)
    record["candidate"]["path"] = portable(verdict.candidate.path)
    (runs / "ship.json").write_text(json.dumps(record, indent=1))
    return verdict
