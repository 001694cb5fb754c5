"""Learning-curve files and plots: one CSV row per epoch or iteration, stable column names.

``write_csv`` / ``read_csv`` are shared by Phase I (``losses.csv``) and Phase II
(``progress.csv``); :func:`plot_curves` draws Phase II runs (one run, or several to compare).
"""

from __future__ import annotations

import csv
import os
from pathlib import Path


def write_csv(history: list[dict], path: str | Path) -> None:
    """The whole history, written beside ``path`` and renamed over it: a reader (the figure,
    the plan, the anchors, a run's resume) never sees half a file, even when the session ends
    the run mid-write."""
    path = Path(path)
    columns = list(dict.fromkeys(k for row in history for k in row))
    partial = path.with_name(path.name + ".partial")
    with open(partial, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(history)
    os.replace(partial, path)


def read_csv(path: str | Path) -> list[dict[str, float]]:
    with open(path, newline="") as f:
        return [
            {k: float(v) if v not in ("", None) else float("nan") for k, v in row.items()}
            for row in csv.DictReader(f)
        ]


CONVERGED_GAIN = 0.01
"""A run counts as converged when its held-out metric gained less than this (relative) over the
last quarter of its iterations."""


def last_quarter_gain(history: list[dict], key: str, fraction: float = 0.25) -> float:
    """Relative change of ``key`` over the last ``fraction`` of a run's iterations.

    From a least-squares line through the run's points in that stretch (a single evaluation is
    noisy; the line is what "still improving" means): (line at the last iteration - line at the
    stretch's start) / |line at its start|. NaN with fewer than two points there, or a line
    through zero at the start."""
    return last_quarter_fit(history, key, fraction)[0]


def last_quarter_fit(history: list[dict], key: str, fraction: float = 0.25) -> tuple[float, float]:
    """(gain, its standard error): :func:`last_quarter_gain` and the scatter the line's own
    residuals put on it (the slope's standard error over the stretch, relative; NaN with fewer
    than three points). A gain smaller than its error is the evaluations' noise, not a rise."""
    import numpy as np

    last = max((r["iteration"] for r in history if r.get("iteration") == r.get("iteration")),
               default=float("nan"))  # fmt: skip
    start = last * (1.0 - fraction)
    points = [
        (r["iteration"], r[key])
        for r in history
        if r.get(key) == r.get(key) and key in r and r["iteration"] >= start
    ]
    if len({it for it, _ in points}) < 2:
        return float("nan"), float("nan")
    x, y = np.array(points, dtype=float).T
    slope, intercept = np.polyfit(x, y, 1)
    first, end = slope * start + intercept, slope * last + intercept
    if first == 0:
        return float("nan"), float("nan")
    gain = float((end - first) / abs(first))
    if len(x) < 3:
        return gain, float("nan")
    residual = y - (slope * x + intercept)
    slope_se = np.sqrt(residual @ residual / (len(x) - 2) / ((x - x.mean()) @ (x - x.mean())))
    return gain, float(slope_se * (last - start) / abs(first))


def curves_of(history: list[dict]) -> tuple[tuple[str, str], ...]:
    """The panels of a run's plot: its env's metric in training and held out, the return, and
    the PPO health figures."""
    keys = dict.fromkeys(k for row in history for k in row)
    metric = next(
        (k for k in ("charts/deliveries", "charts/success", "charts/length") if k in keys),
        "charts/episodic_return",
    )
    name = metric.split("/", 1)[1]
    return (
        (metric, f"{name} (training episodes)"),
        (f"eval/{name}", f"{name} (held-out)"),
        ("charts/episodic_return", "return"),
        ("losses/entropy", "entropy"),
        ("losses/approx_kl", "approx KL"),
        ("losses/value_loss", "value loss"),
    )


def plot_curves(
    history: list[dict],
    path: str | Path,
    title: str = "",
    runs: dict[str, list[dict]] | None = None,
) -> None:
    """Learning curves of one run (``history``) or several (``runs``: label -> history)."""
    from matplotlib.figure import Figure

    runs = runs or {title or "run": history}
    fig = Figure(figsize=(13, 6.5))
    axes = fig.subplots(2, 3)
    for axis, (key, label) in zip(axes.flat, curves_of(next(iter(runs.values()))), strict=True):
        for name, hist in runs.items():
            x = [r["global_step"] / 1e6 for r in hist if key in r]
            axis.plot(
                x,
                [r[key] for r in hist if key in r],
                label=name,
                marker="." if len(x) < 30 else None,
            )
        axis.set_title(label)
        axis.set_xlabel("env steps (M)")
        axis.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
