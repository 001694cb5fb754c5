"""The benchmark figure (learning curves, mean and 95 % CI over seeds) and its table.

    scalecomm figure --runs results/figure --out docs/figure_records.png

Reads ``<runs>/<env>/<method>/seed<k>/progress.csv`` (written by :func:`policies.trainer.train`),
takes each run's evaluation rows (the ``eval/<metric>`` column), and draws one panel per
benchmark with one curve per method: the mean over seeds and a band of +- t_{0.975, n-1} s / sqrt(n)
(the 95 % confidence interval of the mean over n seeds). The table gives each method's final
score (mean of a run's last evaluations, then mean and 95 % CI over seeds) beside the paper's
figures, and compares every baseline with SCALE-COMM: "tie" when the two intervals overlap.
With ``worth=True`` it also gives what each seed's messages are worth
(:func:`message_worth`): its final policy on the held-out episodes as trained, against the same
policy with every peer masked, so a method whose score owes nothing to its messages shows it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from policies.benchmarks import FIGURE_ENVS, FINAL_EVALS, PAPER, label
from policies.learning_curves import read_csv
from policies.methods import FIGURE_METHODS
from policies.run_record import revisions_note
from sim_world.marl import benchmark
from sim_world.stats import mean_ci, pooled_sd, seeds_to_separate

METHODS = FIGURE_METHODS


def base_method(folder: str) -> str:
    """The method of a run folder name (``aecomm-dial-gru`` -> ``aecomm-dial``)."""
    for memory in ("-gru", "-lstm"):
        folder = folder.removesuffix(memory)
    return folder


class RunHistory(list):
    """The rows of one run's progress.csv, and whether the run has done all its iterations
    (its config.yaml's ``iterations``; a run without one counts as finished)."""

    finished: bool = True
    path: Path | None = None
    """The run's folder (its checkpoint.pt is the final policy)."""


def run_history(csv_path: Path) -> RunHistory:
    """One run's progress rows, its folder, and whether it has done all its iterations."""
    history = RunHistory(read_csv(csv_path))
    history.path = csv_path.parent
    config = csv_path.with_name("config.yaml")
    if history and config.is_file():
        import yaml

        planned = (yaml.safe_load(config.read_text()) or {}).get("iterations")
        if planned is not None:
            history.finished = int(history[-1].get("iteration", 0)) >= int(planned)
    return history


def figure_folders(root: str | Path, env: str) -> list[str]:
    """The run folders under ``<root>/<env>`` of the figure's methods, in any memory
    (``none``, ``none-gru``, ``none-lstm``), in the figure's order: the figure's protocol trains
    GRU policies, so its folders are named ``M-gru`` and a bare method name would find none."""
    folders = [d.name for d in (Path(root) / env).glob("*") if d.is_dir()]
    ours = [f for f in folders if base_method(f) in METHODS]
    return sorted(ours, key=lambda f: (METHODS.index(base_method(f)), f))


def load_runs(root: str | Path, envs=FIGURE_ENVS, methods=None) -> dict:
    """{env: {method: [one seed's progress rows (a RunHistory), ...]}} for the runs that exist,
    finished or still training; ``methods`` are run folder names (default: the figure's
    methods' folders, :func:`figure_folders`)."""
    runs: dict[str, dict[str, list[list[dict]]]] = {}
    for env in envs:
        for method in figure_folders(root, env) if methods is None else methods:
            for csv_path in sorted((Path(root) / env / method).glob("seed*/progress.csv")):
                rows = run_history(csv_path)
                if rows:
                    runs.setdefault(env, {}).setdefault(method, []).append(rows)
    return runs


def seeds_cell(histories: list[list[dict]]) -> str:
    """The table's seed count, and how many of them are still training."""
    training = sum(not getattr(h, "finished", True) for h in histories)
    return f"{len(histories)} ({training} still training)" if training else str(len(histories))


def eval_curve(histories: list[list[dict]], env: str) -> tuple[np.ndarray, np.ndarray]:
    """(learning steps, per-seed values (S, K)) at the evaluations every seed has."""
    b = benchmark(env)
    key = f"eval/{b.metric}"
    per_seed = [
        {int(r["iteration"]): r[key] * b.scale for r in h if not math.isnan(r.get(key, math.nan))}
        for h in histories
    ]
    steps = sorted(set.intersection(*(set(p) for p in per_seed))) if per_seed else []
    return np.array(steps), np.array([[p[s] for s in steps] for p in per_seed])


def final_scores(histories: list[list[dict]], env: str) -> list[float]:
    """Each seed's final score: the mean of its own last FINAL_EVALS evaluations (not of the
    evaluations every seed has: one seed still training would cut every other seed's score
    back to its own early steps)."""
    out = []
    for h in histories:
        _, values = eval_curve([h], env)
        if values.size:
            out.append(float(values[0, -FINAL_EVALS:].mean()))
    return out


FINAL_EVAL_FILE = "final_eval.json"
"""Cache of :func:`checkpoint_score` in a run's folder, for its checkpoint's iteration."""


def checkpoint_score(run: Path, episodes: int | None = None, masked: bool = False) -> float | None:
    """The score of the run's final policy (its checkpoint) on ``episodes`` held-out episodes
    (default the run's own ``eval_episodes``; greedy or sampled as it evaluated), in the
    figure's units; with ``masked`` every peer's message masked. A run's record (no checkpoint:
    :mod:`policies.run_archive`) gives the scores it was archived with, None for others. The
    episodes are the held-out set's (:func:`policies.evaluate.held_out_batches`):
    10,000 of them hold a run's 1,000 (their first batch) and pin a success rate that 1,000 give
    to about ± 3 points. Cached in the run's ``final_eval.json`` until the checkpoint moves
    on."""
    ckpt_path = Path(run) / "checkpoint.pt"
    cache = Path(run) / FINAL_EVAL_FILE
    if not ckpt_path.is_file():
        return archived_score(run, episodes, masked)
    from policies.checkpoint import config_of, load_checkpoint, load_trained

    iteration = int(load_checkpoint(ckpt_path)["iteration"])
    kept = json.loads(cache.read_text()) if cache.is_file() else {}
    if kept.get("iteration") != iteration:
        kept = {"iteration": iteration, "scores": {}}
    policy, ckpt = load_trained(ckpt_path)
    cfg = config_of(ckpt)
    episodes = episodes or cfg.eval_episodes or 1_000
    key = f"{episodes}/{'masked' if masked else 'read'}"
    if key not in kept["scores"]:
        from policies.evaluate import run_episodes, summarise

        spec = cfg.spec()
        stats = run_episodes(policy, spec, episodes, greedy=cfg.eval_greedy, mask_peers=masked)
        kept["scores"][key] = summarise(stats, spec.metric)["mean"] * benchmark(cfg.env).scale
        cache.write_text(json.dumps(kept, indent=1) + "\n")
    return kept["scores"][key]


def archived_score(run: Path, episodes: int | None, masked: bool) -> float | None:
    """:func:`checkpoint_score` of a run's record (:mod:`policies.run_archive`: no checkpoint,
    the scores it was archived with); None for a score it was not archived with, or a folder
    that is no record."""
    from policies.run_record import ARCHIVE_FILE

    record, cache = Path(run) / ARCHIVE_FILE, Path(run) / FINAL_EVAL_FILE
    if not (record.is_file() and cache.is_file()):
        return None
    kept = json.loads(cache.read_text())
    if kept.get("iteration") != json.loads(record.read_text()).get("iteration"):
        return None
    if episodes is None:
        import yaml

        config = yaml.safe_load((Path(run) / "config.yaml").read_text()) or {}
        episodes = config.get("eval_episodes") or 1_000
    return kept["scores"].get(f"{episodes}/{'masked' if masked else 'read'}")


def message_worth(run: Path) -> tuple[float, float] | None:
    """(score with messages, score with every peer masked) of the run's final policy on the
    run's own held-out episodes (:func:`checkpoint_score`); None for a method that sends nothing
    or a run without a checkpoint. Both evaluations play the same episodes from the same seed,
    so the difference is the messages'."""
    ckpt_path = Path(run) / "checkpoint.pt"
    if not ckpt_path.is_file():  # a record: a method that sends was archived with both
        read, masked = archived_score(run, None, False), archived_score(run, None, True)
        return None if read is None or masked is None else (read, masked)
    from policies.checkpoint import load_trained

    if not load_trained(ckpt_path)[0].sends:
        return None
    return checkpoint_score(run), checkpoint_score(run, masked=True)


def worth_cell(histories: list[list[dict]], env: str) -> str:
    """Per seed, how much better its final policy does with its messages than with every peer
    masked (in the metric's better direction: positive = the messages help); '-' for a method
    that sends nothing; 'training' for a seed still training (its final policy is to come)."""
    higher = benchmark(env).higher_is_better
    cells = []
    for h in histories:
        if not getattr(h, "finished", True):
            cells.append("training")
            continue
        found = message_worth(h.path) if getattr(h, "path", None) else None
        if found is None:
            cells.append("-")
            continue
        read, masked = found
        gain = read - masked if higher else masked - read
        cells.append(f"{gain:+.1f}")
    return ", ".join(cells)


def first_step_reaching(histories: list[list[dict]], env: str, level: float) -> list[float]:
    """Per seed: the first evaluated learning step with metric >= level (nan: never)."""
    steps, values = eval_curve(histories, env)
    out = []
    for row in values:
        hit = np.flatnonzero(row >= level)
        out.append(float(steps[hit[0]]) if hit.size else math.nan)
    return out


def method_colors(runs: dict, envs) -> dict[str, str]:
    """One colour per run folder across every panel, in the order the panels first name them:
    each panel drawing from matplotlib's cycle alone gave a method another colour where
    another method was missing before it."""
    folders = list(dict.fromkeys(m for env in envs for m in runs.get(env, {})))
    cycle = [f"C{k % 10}" for k in range(len(folders))]
    return dict(zip(folders, cycle, strict=True))


def plot(runs: dict, path: str | Path, envs=FIGURE_ENVS) -> Path:
    from matplotlib.figure import Figure

    envs = [e for e in envs if e in runs]
    if not envs:
        raise ValueError("no runs to plot")
    fig = Figure(figsize=(5.2 * len(envs), 4.0))
    axes = fig.subplots(1, len(envs), squeeze=False)
    colors = method_colors(runs, envs)
    for axis, env in zip(axes[0], envs, strict=True):
        drawn = []
        for method in runs[env]:
            steps, values = eval_curve(runs[env][method], env)
            if steps.size == 0:
                continue
            stats = [mean_ci(values[:, k]) for k in range(steps.size)]
            mean = np.array([m for m, _ in stats])
            half = np.nan_to_num(np.array([h for _, h in stats]))
            n = values.shape[0]
            drawn.append(mean)
            color = colors[method]
            axis.plot(steps, mean, label=f"{label(method)} (n={n})", lw=1.6, color=color)
            axis.fill_between(steps, mean - half, mean + half, color=color, alpha=0.18)
        if drawn:  # axes fit the means; with few seeds a t-interval is far wider than the data
            low, high = float(np.min(np.concatenate(drawn))), float(np.max(np.concatenate(drawn)))
            margin = 0.15 * max(high - low, 1e-6)
            axis.set_ylim(low - margin, high + margin)
        b = benchmark(env)
        axis.set_title(env)
        axis.set_xlabel("learning step (PPO iteration, 4,096 env steps)")
        axis.set_ylabel(b.label + ("" if b.higher_is_better else ", lower is better"))
        axis.grid(alpha=0.3)
        if drawn:  # each panel its own: the methods and their seed counts differ by panel
            axis.legend(fontsize=7)
    # One line across three panels; a narrower figure gets two, else the title is cut.
    gap = "; " if len(envs) >= 3 else ";\n"
    fig.suptitle(
        f"Mean and 95 % CI over seeds (bands cut at the axes){gap}evaluation on fixed seeds, "
        "messages at execution",
        fontsize=10 if len(envs) >= 3 else 9,
    )
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    return path


def _compare(ours: tuple[float, float], ref: tuple[float, float], higher: bool) -> str:
    """This method against SCALE-COMM: better / worse, or tie when the CIs overlap."""
    (m, h), (rm, rh) = ours, ref
    if any(math.isnan(x) for x in (m, h, rm, rh)):
        return "n/a"
    if m - h <= rm + rh and rm - rh <= m + h:
        return "tie"
    return "better" if (m > rm) == higher else "worse"


def table(runs: dict, envs=FIGURE_ENVS, worth: bool = False) -> str:
    """Markdown table of final scores beside the paper's numbers; ``worth``: and what each
    seed's messages are worth (:func:`worth_cell`; evaluates each final policy twice, once)."""
    lines = [
        "| benchmark | method | seeds | final score (mean ± 95 % CI) | paper | vs SCALE-COMM | "
        "first step >= 99 % (per seed) | final score per seed |"
        + (" messages' worth per seed (final policy: as trained - every peer masked) |" if worth
           else ""),
        "|---|---|---|---|---|---|---|---|" + ("---|" if worth else ""),
    ]  # fmt: skip
    for env in envs:
        if env not in runs:
            continue
        b = benchmark(env)
        reference = next((m for m in runs[env] if base_method(m) == "scalecomm"), "scalecomm")
        ref = mean_ci(final_scores(runs[env].get(reference, []), env))
        for method in runs[env]:
            scores = final_scores(runs[env][method], env)
            m, h = mean_ci(scores)
            vs = "" if method == reference else _compare((m, h), ref, b.higher_is_better)
            reach = ""
            if env.startswith("tj-"):
                steps = first_step_reaching(runs[env][method], env, 99.0)
                reach = ", ".join("never" if math.isnan(s) else str(int(s)) for s in steps)
            score = f"{m:.1f} (one seed: no CI)" if math.isnan(h) else f"{m:.1f} ± {h:.1f}"
            lines.append(
                f"| {env} ({b.label}) | {label(method)} | {seeds_cell(runs[env][method])} | "
                f"{score} | "
                f"{PAPER.get(env, {}).get(base_method(method), '')} | {vs} | {reach} | "
                f"{', '.join(f'{x:.1f}' for x in scores)} |"
                + (f" {worth_cell(runs[env][method], env)} |" if worth else "")
            )
    notes = [seeds_needed_note(env, runs[env]) for env in envs if env in runs]
    notes += [revisions_note(f"{env}/{method}", [h.path for h in runs[env][method] if h.path])
              for env in envs if env in runs for method in runs[env]]  # fmt: skip
    return "\n".join(lines) + "\n" + "".join(f"\n- {n}" for n in notes if n) + "\n"


SEPARATE = 0.10
"""The difference the seeds-needed note asks about: 10 % of a panel's mean final score."""


def seeds_needed_note(env: str, panel: dict) -> str:
    """How many seeds per method this panel needs for 95 % intervals that separate two methods
    10 % apart, at its seed-to-seed spread (the per-method sds pooled); '' without any method
    of two seeds or more."""
    per_method = [final_scores(h, env) for h in panel.values()]
    sd = pooled_sd(per_method)
    if math.isnan(sd):
        return ""
    pooled = sum(len(scores) > 1 for scores in per_method)
    everything = [x for s in per_method for x in s]
    difference = SEPARATE * abs(float(np.mean(everything)))
    n = seeds_to_separate(sd, difference)
    have = min(len(s) for s in per_method)
    need = "more than 1,000" if n is None else str(n)
    return (
        f"{env}: {need} seeds per method separate two methods 10 % apart "
        f"({difference:.1f}, 10 % of the panel's mean) at its seed sd {sd:.1f} "
        f"(pooled over {pooled} methods); the fewest any method has here: {have}"
    )
