"""The benchmark figure (learning curves, mean and 95 % CI over seeds) and its table.

    python -m policies.marl.cli figure --runs runs/marl --out docs/marl_benchmarks.png

Reads ``<runs>/<env>/<method>/seed<k>/progress.csv`` (written by :func:`policies.marl.ppo.train`),
takes each run's evaluation rows (the ``eval/<metric>`` column), and draws one panel per
benchmark with one curve per method: the mean over seeds and a band of +- t_{0.975, n-1} s / sqrt(n)
(the 95 % confidence interval of the mean over n seeds). The table gives each method's final
score (mean of a run's last evaluations, then mean and 95 % CI over seeds) beside the paper's
figures, and compares every baseline with SCALE-COMM: "tie" when the two intervals overlap.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from policies.learning_curves import read_csv
from policies.marl.benchmarks import FIGURE_ENVS, FINAL_EVALS, LABELS, PAPER
from policies.marl.methods import METHODS
from sim_world.marl import benchmark

T_975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228]
"""Two-sided 95 % Student-t quantiles for 1..10 degrees of freedom."""


def t_quantile(df: int) -> float:
    return T_975[df - 1] if df <= len(T_975) else 1.96


def mean_ci(values) -> tuple[float, float]:
    """Mean and half-width of its 95 % CI (nan half-width for a single value)."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), math.nan
    return float(v.mean()), t_quantile(v.size - 1) * float(v.std(ddof=1)) / math.sqrt(v.size)


def load_runs(root: str | Path, envs=FIGURE_ENVS, methods=METHODS) -> dict:
    """{env: {method: [rows of one seed's progress.csv, ...]}} for the runs that exist."""
    runs: dict[str, dict[str, list[list[dict]]]] = {}
    for env in envs:
        for method in methods:
            for csv_path in sorted((Path(root) / env / method).glob("seed*/progress.csv")):
                rows = read_csv(csv_path)
                if rows:
                    runs.setdefault(env, {}).setdefault(method, []).append(rows)
    return runs


def eval_curve(histories: list[list[dict]], env: str):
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
    """Each seed's final score: the mean of its last FINAL_EVALS evaluations."""
    _, values = eval_curve(histories, env)
    return [] if values.size == 0 else values[:, -FINAL_EVALS:].mean(axis=1).tolist()


def first_step_reaching(histories: list[list[dict]], env: str, level: float) -> list[float]:
    """Per seed: the first evaluated learning step with metric >= level (nan: never)."""
    steps, values = eval_curve(histories, env)
    out = []
    for row in values:
        hit = np.flatnonzero(row >= level)
        out.append(float(steps[hit[0]]) if hit.size else math.nan)
    return out


def plot(runs: dict, path: str | Path, envs=FIGURE_ENVS) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = [e for e in envs if e in runs]
    if not envs:
        raise ValueError("no runs to plot")
    fig, axes = plt.subplots(1, len(envs), figsize=(5.2 * len(envs), 4.0), squeeze=False)
    for axis, env in zip(axes[0], envs, strict=True):
        drawn = []
        for method in METHODS:
            if method not in runs[env]:
                continue
            steps, values = eval_curve(runs[env][method], env)
            if steps.size == 0:
                continue
            stats = [mean_ci(values[:, k]) for k in range(steps.size)]
            mean = np.array([m for m, _ in stats])
            half = np.nan_to_num(np.array([h for _, h in stats]))
            n = values.shape[0]
            drawn.append(mean)
            (line,) = axis.plot(steps, mean, label=f"{LABELS[method]} (n={n})", lw=1.6)
            axis.fill_between(steps, mean - half, mean + half, color=line.get_color(), alpha=0.18)
        if drawn:  # axes fit the means; with few seeds a t-interval is far wider than the data
            low, high = float(np.min(np.concatenate(drawn))), float(np.max(np.concatenate(drawn)))
            margin = 0.15 * max(high - low, 1e-6)
            axis.set_ylim(low - margin, high + margin)
        b = benchmark(env)
        axis.set_title(env)
        axis.set_xlabel("learning step (PPO iteration, 4,096 env steps)")
        axis.set_ylabel(b.label + ("" if b.higher_is_better else ", lower is better"))
        axis.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(
        "Mean and 95 % CI over seeds (bands cut at the axes); evaluation on fixed seeds, "
        "messages at execution"
    )
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _compare(ours: tuple[float, float], ref: tuple[float, float], higher: bool) -> str:
    """This method against SCALE-COMM: better / worse, or tie when the CIs overlap."""
    (m, h), (rm, rh) = ours, ref
    if any(math.isnan(x) for x in (m, h, rm, rh)):
        return "n/a"
    if m - h <= rm + rh and rm - rh <= m + h:
        return "tie"
    return "better" if (m > rm) == higher else "worse"


def table(runs: dict, envs=FIGURE_ENVS) -> str:
    """Markdown table of final scores beside the paper's numbers."""
    lines = [
        "| benchmark | method | seeds | final score (mean ± 95 % CI) | paper | vs SCALE-COMM | "
        "first step >= 99 % (per seed) | final score per seed |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for env in envs:
        if env not in runs:
            continue
        b = benchmark(env)
        ref = mean_ci(final_scores(runs[env].get("scalecomm", []), env))
        for method in METHODS:
            if method not in runs[env]:
                continue
            scores = final_scores(runs[env][method], env)
            m, h = mean_ci(scores)
            vs = "" if method == "scalecomm" else _compare((m, h), ref, b.higher_is_better)
            reach = ""
            if env.startswith("tj-"):
                steps = first_step_reaching(runs[env][method], env, 99.0)
                reach = ", ".join("never" if math.isnan(s) else str(int(s)) for s in steps)
            score = f"{m:.1f} (one seed: no CI)" if math.isnan(h) else f"{m:.1f} ± {h:.1f}"
            lines.append(
                f"| {env} ({b.label}) | {LABELS[method]} | {len(scores)} | {score} | "
                f"{PAPER.get(env, {}).get(method, '')} | {vs} | {reach} | "
                f"{', '.join(f'{x:.1f}' for x in scores)} |"
            )
    return "\n".join(lines) + "\n"
