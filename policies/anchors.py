"""The published numbers our grid runs can be set against, side by side ("published | ours").

    scalecomm anchors --runs runs/marl20 runs/marl20_team --out docs/anchors.md

Each :class:`Anchor` is one published number (its source, and how the source states it) and the
runs of ours that reproduce its set-up: a run folder (``<env>/<method>/seed<k>``) under any of
the roots whose ``config.yaml`` has the anchor's settings (for example CommNet's team-mean
reward, ``team_reward: 1.0``). Every anchor also asks the figure's protocol: the sources' budget
(:data:`policies.benchmarks.ITERATIONS`) and a recurrent policy, so that a short or a
feed-forward run is never counted as a reproduction. Ours is the final score of each matching
seed (:func:`policies.figure.final_scores`), their mean and Student t interval; beside it, the
benchmark's best rule without messages on the same held-out episodes (the room: a learned row
at that level has learned nothing a simple rule does not do); the goal column checks the
issue's target for that row, as measured.

Published numbers with no set-up of ours to match them (another env's rules, a reward scale no
source has) are rows too, saying why, so the table shows what is and is not reproduced.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from policies.benchmarks import FIGURE_ENVS, ITERATIONS, LONG_ITERATIONS, MEMORY, PAPER, label
from policies.figure import RunHistory, checkpoint_score, final_scores, run_history
from sim_world.marl import benchmark
from sim_world.stats import mean_ci


@dataclass(frozen=True)
class Anchor:
    """One published number and what of ours reproduces it."""

    env: str
    """The benchmark (a :func:`sim_world.marl.benchmark` name)."""
    row: str
    """The published row's name, as its source calls it."""
    source: str
    """Where the number is published (paper and table or figure)."""
    published: str
    """The number as the source states it, in the figure's units (success in %)."""
    value: float | None = None
    """The published mean, for the difference column; None when the source gives only text or
    a curve."""
    method: str | None = None
    """Our run folder's method (``none``, ``dial``, ...; the memory suffix is added); None when
    nothing of ours can reproduce the row (then ``note`` says why)."""
    settings: tuple[tuple[str, object], ...] = ()
    """Config keys (dotted, as in config.yaml) the matching runs must have, besides the
    figure's protocol."""
    goal: tuple[str, float] | None = None
    """The issue's target for our row: ("within", d) of ``value``, or ("at least", v)."""
    note: str = ""
    """What differs from the source's set-up, or why the row cannot be matched."""
    iterations: int | None = None
    """The learning steps the matching runs must have; None: the figure's budget
    (:data:`policies.benchmarks.ITERATIONS`). A longer budget is a row of its own, so runs of
    two budgets never share a mean."""


def _approximate(text: str) -> float | None:
    """The paper's "~ 35" as 35.0; None for a statement that is not one number."""
    number = text.removeprefix("~").strip()
    try:
        return float(number)
    except ValueError:
        return None


PER_CAR = (("team_reward", 0.0),)
TEAM_MEAN = (("team_reward", 1.0),)

ANCHORS: tuple[Anchor, ...] = (
    Anchor("tj-easy", "IC (independent controllers, no communication)", "IC3Net, Table 2",
           "30.2 ± 0.4", 30.2, "none", PER_CAR, ("within", 3.0),
           "JaxMARL's re-run (20 seeds, rate 0.3): 28.2"),
    Anchor("tj-easy", "IRIC (independent, each car's own reward)", "IC3Net, Table 2",
           "29.8 ± 0.7", 29.8, "none", PER_CAR, ("within", 3.0),
           "JaxMARL's re-run: 28.2"),
    Anchor("tj-easy", "CommNet (continuous channel, team-mean reward)", "IC3Net, Table 2",
           "93.0 ± 4.2", 93.0, "dial", TEAM_MEAN, ("at least", 80.0),
           "JaxMARL's re-run: 89.4 ± 15.7. Ours is DIAL's channel (sigmoid + noise, the "
           "receivers' loss reaching the sender) read at t + 1; CommNet's passes run inside "
           "one step"),
    Anchor("tj-easy", "IC3Net (gated channel, each car's own reward)", "IC3Net, Table 2",
           "93.0 ± 3.7", 93.0, "dial", PER_CAR, ("at least", 80.0),
           "JaxMARL's re-run: 86.6 ± 5.9. Ours has no communication gate: the same DIAL "
           "channel on each car's own reward"),
    Anchor("tj-easy", "IC3Net (gated channel, each car's own reward)", "IC3Net, Table 2",
           "93.0 ± 3.7", 93.0, "dial", PER_CAR, ("at least", 80.0),
           "the row above at 4x the figure's budget (IC3Net's own is 26x): does the channel "
           "leave its plateau given longer?", iterations=LONG_ITERATIONS["tj-easy"]),
    Anchor("find-goal", "no-comm", "AEComm, Figure 3 (FindGoal)", "~ 160", 160.0, "none",
           note="read off the curve at 300,000 A3C updates (about 6 M env steps), +- 5 steps; its "
           "10-seed 95 % band spans about 40-250; 100 episodes per seed; the paper prints no "
           "FindGoal number"),
    Anchor("find-goal", "ae-comm", "AEComm, Figure 3 (FindGoal)", "~ 131", 131.0, "aecomm",
           note="read off the curve as the row above; ae-rl-comm (Figure 4) about 140"),
    Anchor("pp-7x7", "AEComm, both prey caught (% of episodes)", "CACL (ICLR 2024)", "51.7 %",
           note="CACL's Predator-Prey (capture from all four sides, predators blind to each "
           "other, negative rewards) is not ma-gym's PredatorPrey7x7: not reproduced"),
    Anchor("pp-7x7", "CACL, both prey caught (% of episodes)", "CACL (ICLR 2024)", "68.3 %",
           note="as the row above: another Predator-Prey"),
    *(
        Anchor(env, f"{label(method)} (the paper's figure)", "SCALE-COMM paper, Benchmark "
               "results", text, _approximate(text), method=method,
               note="no public source gives this number"
               + ("; the paper's PP reward (about 35) is on neither CACL's scale nor IC3Net's "
                  "(<= 0); ma-gym 7x7's ceiling summed over 4 predators is about 39.9"
                  if env == "pp-7x7" else ""))
        for env, rows in PAPER.items()
        for method, text in rows.items()
    ),
)  # fmt: skip
"""Every number the figure's benchmarks can be set against (facts: shared BENCHMARK_FACTS.md)."""


def protocol(env: str, iterations: int | None = None) -> tuple[tuple[str, object], ...]:
    """What every anchor's runs must have: the sources' budget (or the anchor's own
    ``iterations``) and the figure's memory."""
    return (("iterations", iterations or ITERATIONS[env]), ("policy.memory", MEMORY))


def _lookup(config: dict, dotted: str):
    node = config
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return _MISSING
        node = node[part]
    return node


_MISSING = object()


def matches(config: dict, settings) -> bool:
    """Whether a run's config has every (dotted key, value) of ``settings``; numbers compare as
    numbers (a config's ``1`` is an anchor's ``1.0``; ``true`` is not a number)."""
    for key, want in settings:
        have = _lookup(config, key)
        if have is _MISSING:
            return False
        if isinstance(want, (int, float)) and not isinstance(want, bool):
            if isinstance(have, bool) or not isinstance(have, (int, float)):
                return False
            if float(have) != float(want):
                return False
        elif have != want:
            return False
    return True


@dataclass
class Reproduction:
    """Our runs for one anchor."""

    anchor: Anchor
    runs: list[RunHistory] = field(default_factory=list)
    """Matching runs, finished or still training."""
    episodes: int | None = None
    """Score each seed's final policy on this many held-out episodes (and the rule on the same
    ones); None: the mean of its last evaluations (:func:`policies.figure.final_scores`)."""

    @property
    def scores(self) -> list[float]:
        """The finished seeds' final scores (a seed still training has no final score yet)."""
        finished = [r for r in self.runs if r.finished]
        if self.episodes:
            scores = (checkpoint_score(r.path, self.episodes) for r in finished)
            return [score for score in scores if score is not None]
        return final_scores(finished, self.anchor.env)

    @property
    def unscored(self) -> int:
        """Finished seeds without a score on ``episodes`` episodes: records archived with other
        ``--episodes`` (no checkpoint to play them again), left out of the mean."""
        if not self.episodes:
            return 0
        finished = [r for r in self.runs if r.finished]
        return sum(checkpoint_score(r.path, self.episodes) is None for r in finished)

    @property
    def training(self) -> int:
        return sum(not r.finished for r in self.runs)


def reproductions(roots, anchors=ANCHORS, episodes: int | None = None) -> list[Reproduction]:
    """Each anchor with its matching runs under ``roots`` (``<root>/<env>/<method>-<memory>/
    seed<k>``); ``episodes``: see :attr:`Reproduction.episodes`."""
    import yaml

    out = []
    order = {env: k for k, env in enumerate(FIGURE_ENVS)}
    for anchor in sorted(anchors, key=lambda a: order.get(a.env, len(order))):
        found = Reproduction(anchor, episodes=episodes)
        if anchor.method is not None:
            wanted = protocol(anchor.env, anchor.iterations) + anchor.settings
            for root in roots:
                folder = Path(root) / anchor.env / f"{anchor.method}-{MEMORY}"
                for csv_path in sorted(folder.glob("seed*/progress.csv")):
                    config_path = csv_path.with_name("config.yaml")
                    if not config_path.is_file():
                        continue
                    config = yaml.safe_load(config_path.read_text()) or {}
                    history = run_history(csv_path)
                    if history and matches(config, wanted):
                        found.runs.append(history)
        out.append(found)
    return out


RULE_EVAL_FILE = "rule_eval.json"
"""Cache of :func:`rule_score` in a run's folder: {"<rule>/<episodes>": score}. The rule plays
the episodes the run's config names, so the score holds as long as the config does (10,000
Find-Goal episodes of the rule took minutes each time the table was made)."""


def rule_score(run: RunHistory, episodes: int | None = None) -> tuple[str, float] | None:
    """(name, score) of the benchmark's best rule without messages
    (:data:`sim_world.marl.rules.NO_MESSAGE_RULE`) on the run's own held-out episodes (or on
    ``episodes`` of them), in the figure's units: the level a learned row must beat to have
    learned anything a simple rule does not do. None for an env without such a rule. Cached in
    the run's ``rule_eval.json``."""
    import yaml

    from policies.evaluate import rule_episodes, summarise
    from policies.train_config import TrainConfig
    from sim_world.config_io import config_from_dict
    from sim_world.marl.rules import NO_MESSAGE_RULE

    config = yaml.safe_load((Path(run.path) / "config.yaml").read_text()) or {}
    cfg = config_from_dict(TrainConfig, config)
    rule = NO_MESSAGE_RULE.get(cfg.env)
    if rule is None:
        return None
    name = rule.__name__.replace("_", "-")
    n = episodes or cfg.eval_episodes or 1_000
    cache = Path(run.path) / RULE_EVAL_FILE
    kept = json.loads(cache.read_text()) if cache.is_file() else {}
    if f"{name}/{n}" not in kept:
        spec = cfg.spec()
        stats = rule_episodes(rule, spec, n)
        kept[f"{name}/{n}"] = summarise(stats, spec.metric)["mean"] * benchmark(cfg.env).scale
        cache.write_text(json.dumps(kept, indent=1) + "\n")
    return name, kept[f"{name}/{n}"]


def goal_cell(anchor: Anchor, mean: float) -> str:
    """The issue's target for the row and whether our mean meets it."""
    if anchor.goal is None or math.isnan(mean):
        return ""
    kind, amount = anchor.goal
    if kind == "within":
        met = abs(mean - anchor.value) <= amount
        return f"within {amount:g} of {anchor.value:g}: {'met' if met else 'not met'}"
    met = mean >= amount
    return f">= {amount:g}: {'met' if met else 'not met'}"


def scoring(found: list[Reproduction]) -> str:
    """How the seeds' scores were taken, for the table's header and the plot's title."""
    episodes = next((rep.episodes for rep in found if rep.episodes), None)
    if episodes:
        return f"each seed's final policy on {episodes:,} held-out episodes"
    return "each seed's last evaluations"


def table(found: list[Reproduction]) -> str:
    """Markdown: one line per anchor, published beside ours."""
    lines = [
        f"| benchmark | published row | source | published | ours: runs | seeds | ours (mean ± "
        f"95 % CI; {scoring(found)}) | ours - published | the rule without messages, same "
        "held-out episodes | goal | note |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    rules: dict[str, str] = {}  # the rule's cell, once per env and held-out episodes
    for rep in found:
        a = rep.anchor
        b = benchmark(a.env)
        rule = ""
        if a.method is None:
            runs, seeds, ours, diff, goal = "not reproducible here", "", "", "", ""
        else:
            settings = ", ".join(
                [f"{k}={v}" for k, v in a.settings]
                + ([f"{a.iterations:,} learning steps"] if a.iterations else [])
            )
            runs = f"{a.method}-{MEMORY}" + (f" ({settings})" if settings else "")
            scores = rep.scores
            seeds = str(len(scores)) + (
                f" (+{rep.training} still training)" if rep.training else ""
            )
            if rep.unscored:
                seeds += f" (+{rep.unscored} recorded without {rep.episodes:,} episodes)"
            m, h = mean_ci(scores)
            if not scores:
                ours, diff, goal = "no run yet", "", ""
            else:
                ours = f"{m:.1f}" + (" (one seed)" if math.isnan(h) else f" ± {h:.1f}")
                ours += " [" + ", ".join(f"{s:.1f}" for s in scores) + "]"
                diff = "" if a.value is None else f"{m - a.value:+.1f}"
                goal = goal_cell(a, m)
                first = next(r for r in rep.runs if r.finished)
                key = (Path(first.path) / "config.yaml").read_text() + f"{rep.episodes}"
                if key not in rules:
                    found_rule = rule_score(first, rep.episodes)
                    rules[key] = (
                        "" if found_rule is None else f"{found_rule[0]}: {found_rule[1]:.1f}"
                    )
                rule = rules[key]
        lines.append(
            f"| {a.env} ({b.label}) | {a.row} | {a.source} | {a.published} | {runs} | {seeds} | "
            f"{ours} | {diff} | {rule} | {goal} | {a.note} |"
        )
    return "\n".join(lines) + "\n"


def plot(found: list[Reproduction], path: str | Path) -> Path:
    """One panel per benchmark: each reproducible anchor's published number (with its interval
    where the source gives one) beside ours (mean and 95 % CI over seeds, and every seed)."""
    from matplotlib.figure import Figure

    shown = [r for r in found if r.anchor.method is not None and r.anchor.value is not None]
    envs = list(dict.fromkeys(r.anchor.env for r in shown))
    if not envs:
        raise ValueError("no anchor with a published number to draw")
    fig = Figure(figsize=(6.0 * len(envs), 0.9 + 0.55 * max(
        sum(r.anchor.env == e for r in shown) for e in envs)))  # fmt: skip
    axes = fig.subplots(1, len(envs), squeeze=False)[0]
    for axis, env in zip(axes, envs, strict=True):
        rows = [r for r in shown if r.anchor.env == env]
        for y, rep in enumerate(rows):
            a = rep.anchor
            spread = _published_spread(a.published)
            axis.errorbar([a.value], [y + 0.15], xerr=[[spread], [spread]], fmt="s", color="0.3",
                          capsize=3, label="published")  # fmt: skip
            scores = rep.scores
            if scores:
                m, h = mean_ci(scores)
                axis.errorbar([m], [y - 0.15], xerr=None if math.isnan(h) else [[h], [h]],
                              fmt="o", color="tab:blue", capsize=3,
                              label="ours (mean, 95 % CI)")  # fmt: skip
                axis.plot(scores, [y - 0.15] * len(scores), "x", color="tab:blue", alpha=0.5,
                          label="ours, each seed")  # fmt: skip
        axis.set_ylim(-0.6, len(rows) - 0.4)
        names = [
            f"{r.anchor.row.split(' (')[0]} [{r.anchor.source.split(',')[0]}]"
            + (f" {r.anchor.iterations:,} steps" if r.anchor.iterations else "")
            for r in rows
        ]
        axis.set_yticks(range(len(rows)), names)
        axis.set_xlabel(benchmark(env).label)
        axis.set_title(env)
        axis.grid(alpha=0.3, axis="x")
        unique = dict(zip(*reversed(axis.get_legend_handles_labels()), strict=True))
        axis.legend(unique.values(), unique.keys(), fontsize=7, loc="best")
    fig.suptitle("Published anchors and our runs at the sources' budget (x: each seed; "
                 f"{scoring(found)})", fontsize=10)  # fmt: skip
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    return path


def _published_spread(text: str) -> float:
    """The ± of a published number ("93.0 ± 4.2" -> 4.2; 0 without one)."""
    if "±" not in text:
        return 0.0
    return float(text.split("±")[1].split()[0])
