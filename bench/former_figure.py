"""Issue 19's "nothing lost" for the grids: runs of the one trainer at the former figure's settings
against the former figure's per-seed scores.

    python bench/former_figure.py --runs runs/fig19_old [--message-worth] [--out table.md]

The former figure (docs/marl.md, "Results": the pre-merge grid trainer, 5 seeds, feed-forward,
messages read in the step they were sent, 64 fixed evaluation episodes) is the reference; its
per-seed final scores are kept below as it published them. For every benchmark and method with
at least one finished run, the table gives our finished seeds, both means with 95 % Student t
intervals, and Welch's two-sample t-test and the Mann-Whitney U test of "the two trainers' seeds
come from one distribution". With two or more seeds on each side those tests, not whether one
seed falls inside the former mean's interval, say whether something was lost: a mean's interval
is not where single seeds must fall, and the former trainer's own seeds fall outside it too.
Runs still training are left out (named in a note).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from policies.benchmarks import FIGURE_ENVS  # noqa: E402
from policies.figure import final_scores, load_runs, worth_cell  # noqa: E402
from policies.methods import FIGURE_METHODS  # noqa: E402
from sim_world.marl import benchmark  # noqa: E402
from sim_world.stats import mean_ci  # noqa: E402

FORMER = {
    "tj-easy": {m: [15.6] * 5 for m in FIGURE_METHODS},
    "pp-7x7": {
        "none": [28.0, 9.6, 1.4, 2.0, 16.3],
        "scalecomm": [5.8, 4.0, 3.1, 14.5, 1.8],
        "aecomm": [5.2, 23.3, 4.6, 11.5, 12.1],
        "aecomm-dial": [28.3, 17.6, 8.9, 7.7, 25.9],
        "cacl": [4.8, 19.2, 2.3, 4.4, 3.3],
        "cacl-dial": [17.9, 3.9, 16.9, 25.6, 20.3],
    },
    "find-goal": {
        "none": [283.4, 261.3, 323.9, 258.1, 209.1],
        "scalecomm": [377.4, 328.6, 215.6, 227.1, 320.1],
        "aecomm": [281.0, 326.8, 313.0, 270.3, 256.1],
        "aecomm-dial": [209.3, 219.5, 251.7, 205.1, 328.1],
        "cacl": [244.5, 309.9, 235.9, 310.5, 286.4],
        "cacl-dial": [202.5, 286.0, 260.9, 252.2, 303.3],
    },
}
"""The former figure's per-seed final scores, seeds 0-4 (docs/marl.md, "Results")."""


def two_sample(ours: list[float], former: list[float]) -> tuple[float, float]:
    """(Welch's t-test p, Mann-Whitney U p), two-sided; nan without two seeds on each side or
    when both samples are constant."""
    from scipy import stats

    if len(ours) < 2 or len(former) < 2:
        return math.nan, math.nan
    if len(set(ours)) == 1 and len(set(former)) == 1:
        return math.nan, math.nan
    welch = stats.ttest_ind(ours, former, equal_var=False).pvalue
    mwu = stats.mannwhitneyu(ours, former, alternative="two-sided").pvalue
    return float(welch), float(mwu)


def _interval(values: list[float]) -> str:
    m, h = mean_ci(values)
    return f"{m:.1f}" if math.isnan(h) else f"{m:.1f} ± {h:.1f}"


def _p(x: float) -> str:
    return "-" if math.isnan(x) else f"{x:.2f}"


def table(runs_root: str | Path, worth: bool = False) -> str:
    """The markdown comparison (see the module docstring)."""
    runs = load_runs(runs_root, envs=FIGURE_ENVS, methods=FIGURE_METHODS)
    head = (
        "| benchmark | method | ours: finished seeds | ours, mean ± 95 % CI | former (5 seeds) "
        "| former, mean ± 95 % CI | Welch p | Mann-Whitney p |"
    )
    lines = [head + (" messages' worth per seed |" if worth else ""), "|---" * 8 + "|"]
    lines[-1] += "---|" if worth else ""
    training = []
    for env in FIGURE_ENVS:
        for method in FIGURE_METHODS:
            seeds = runs.get(env, {}).get(method, [])
            training += [f"{env}/{method}/{h.path.name}" for h in seeds if not h.finished]
            done = [h for h in seeds if h.finished]
            if not done:
                continue
            ours, former = final_scores(done, env), FORMER[env][method]
            welch, mwu = two_sample(ours, former)
            row = (
                f"| {env} ({benchmark(env).label}) | {method} | "
                f"{', '.join(f'{x:.1f}' for x in ours)} | {_interval(ours)} | "
                f"{', '.join(f'{x:.1f}' for x in former)} | {_interval(former)} | "
                f"{_p(welch)} | {_p(mwu)} |"
            )
            lines.append(row + (f" {worth_cell(done, env)} |" if worth else ""))
    text = "\n".join(lines) + "\n"
    if training:
        text += f"\nStill training, left out: {', '.join(training)}.\n"
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", default="runs/fig19_old", help="root of the run directories")
    parser.add_argument(
        "--message-worth", action="store_true",
        help="also each seed's final policy with its peers against every peer masked",
    )  # fmt: skip
    parser.add_argument("--out", help="also write the table to this file")
    args = parser.parse_args(argv)
    if not Path(args.runs).is_dir():
        print(f"error: {args.runs}: no such directory", file=sys.stderr)
        return 2
    text = table(args.runs, args.message_worth)
    if args.out:
        Path(args.out).write_text(text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
