"""What a grid's runs will cost before they run: a plan in CPU hours.

Each distinct run config of the grid (the runs' settings but the seed) is trained here for a
few learning steps and its evaluation played once; the runs still to train are priced from
those CPU seconds: the set-up (Phase I included) for a run not yet begun, the learning steps it
has left, and its evaluations. A run cut short by the end of a session is priced from where its
``progress.csv`` stops. The grid's ``timing.csv`` (:mod:`policies.grid`) records what the runs
then did cost, so a plan can be checked against it; with the grid's records
(:mod:`policies.run_archive`) the plan does that itself: each config's recorded runs are set
against the price of a whole run of it, and the total is given again at their ratio (a training
beside others costs more CPU than the few steps measured here alone).

CPU seconds, not wall seconds: on a shared machine wall time swings with the load; the CPU a
run needs does not, and it divides by the cores a cluster gives (``--ray-address``).
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from policies.grid import Task
from policies.train_config import TrainConfig


@dataclass(frozen=True)
class RunCost:
    """CPU seconds of one run config, measured on this machine."""

    setup_s: float
    """Building the run before its first learning step (Phase I's self-supervised epochs
    included, for a method that has them)."""
    step_s: float
    """One learning step: the rollout and the PPO update (mean of the steps measured)."""
    eval_s: float
    """One evaluation of ``eval_episodes`` held-out episodes (0 when the run evaluates none)."""


@dataclass(frozen=True)
class PlanRow:
    """The runs of one config still to train, and what they will cost."""

    config: str
    """The config's name: its runs' grid key without the seed."""
    runs: int
    """Runs of this config still to train (begun or not)."""
    steps_left: int
    """Their learning steps still to take, summed."""
    evals_left: int
    """Their evaluations still to play, summed."""
    cost: RunCost
    """The config's measured CPU seconds."""
    fresh: int
    """Runs not yet begun: each pays the set-up once."""
    run_price_s: float = 0.0
    """The price of one whole run's learning steps and evaluations (no set-up): what a recorded
    run's CPU seconds are set against."""
    recorded_s: tuple[float, ...] = ()
    """CPU seconds of each finished run of this config in the grid's records (the same budget
    and evaluations; :func:`recorded_costs`): what a whole run did cost."""

    @property
    def cpu_hours(self) -> float:
        c = self.cost
        seconds = self.fresh * c.setup_s + self.steps_left * c.step_s + self.evals_left * c.eval_s
        return seconds / 3600.0


def evaluations(cfg: TrainConfig, done: int) -> int:
    """The evaluations a run of ``cfg`` plays after learning step ``done``: every
    ``eval_every`` steps and at the last (as :func:`policies.trainer.run_iteration` does)."""
    if cfg.eval_episodes <= 0:
        return 0
    points = set(range(done + 1, cfg.iterations + 1))
    if cfg.eval_every:
        points = {i for i in points if i % cfg.eval_every == 0} | (points & {cfg.iterations})
    else:
        points &= {cfg.iterations}
    return len(points)


def steps_done(out: str | Path) -> int:
    """Learning steps a run folder already holds (the rows of its ``progress.csv``; 0 when it
    has none). A run the grid already finished is not asked about: it is not a task."""
    path = Path(out) / "progress.csv"
    if not path.is_file():
        return 0
    with open(path) as f:
        return max(sum(1 for _ in f) - 1, 0)


def spent(root: str | Path) -> tuple[float, int, int]:
    """(CPU hours, runs, runs with uncounted steps) of every learning step recorded under
    ``root``: the sum of each run's ``progress.csv`` ``time/cpu_s``, over every session a run
    spanned (a grid's ``timing.csv`` holds only the stretches that finished inside one call, so
    runs resumed across sessions go short there). Steps logged before the column existed are
    not counted; the third number says how many runs have such steps."""
    from policies.run_record import run_cpu_seconds

    seconds, runs, partial = 0.0, 0, 0
    for path in sorted(Path(root).rglob("progress.csv")):
        cpu_s, complete = run_cpu_seconds(path.parent)
        seconds += cpu_s
        runs += 1
        partial += not complete
    return seconds / 3600.0, runs, partial


def spent_line(root: str | Path) -> str:
    """One line for a grid's report: what its learning steps cost, every session's."""
    hours, runs, partial = spent(root)
    note = f" ({partial} with steps from before the count began, not counted)" if partial else ""
    return f"learning steps under {root}: {hours:.2f} CPU hours over {runs} runs{note}"


COST_FIELDS = ("iterations", "eval_every", "eval_episodes", "num_envs", "rollout_steps")
"""The config fields that set a run's size: a record counts for a config's price only when it
has the same."""


def recorded_costs(records: str | Path, config: str, cfg: TrainConfig) -> tuple[float, ...]:
    """CPU seconds of every finished run of ``config`` recorded under ``records`` (its
    ``archive.json``: every learning step counted, evaluations included) whose size
    (:data:`COST_FIELDS`) is ``cfg``'s."""
    import yaml

    from policies.run_record import ARCHIVE_FILE

    costs = []
    for archive in sorted((Path(records) / config).glob(f"seed*/{ARCHIVE_FILE}")):
        facts = json.loads(archive.read_text())
        saved = yaml.safe_load((archive.parent / "config.yaml").read_text()) or {}
        same = all(saved.get(key) == getattr(cfg, key) for key in COST_FIELDS)
        if same and facts.get("cpu_s_complete") and facts.get("learning_steps") == cfg.iterations:
            costs.append(float(facts["cpu_s"]))
    return tuple(costs)


def measure(cfg: TrainConfig, steps: int = 1) -> RunCost:
    """Train ``cfg`` here for 1 + ``steps`` learning steps (no evaluation, nothing written),
    then play one of its evaluations; the first step (warm-up: first allocations, caches) is
    counted in the set-up."""
    from policies.evaluate import run_episodes
    from policies.trainer import train

    short = replace(cfg, iterations=1 + steps, eval_episodes=0, progress=False, tensorboard=False)
    start = time.process_time()
    state = train(short)
    total = time.process_time() - start
    per_step = [row["time/cpu_s"] for row in state.history[1:]]
    step_s = sum(per_step) / len(per_step)
    eval_s = 0.0
    if cfg.eval_episodes > 0:
        tic = time.process_time()
        run_episodes(state.policy, state.spec, cfg.eval_episodes, greedy=cfg.eval_greedy)
        eval_s = time.process_time() - tic
    return RunCost(setup_s=max(total - sum(per_step), 0.0), step_s=step_s, eval_s=eval_s)


def task_config(task: Task) -> TrainConfig:
    """The training config a grid task of ``policies.cli:timed_command`` will run."""
    from policies.cli import parse, train_config_from_args, train_parser

    argv = list(task.kwargs["argv"])
    if argv[:1] != ["train"]:
        raise ValueError(f"{task.key}: only training runs can be planned, not {argv[:1]}")
    return train_config_from_args(parse(train_parser(), argv[1:]))


def config_name(task: Task) -> str:
    """A task's key without its seed (``tj-easy/none-gru/seed0`` -> ``tj-easy/none-gru``): the
    runs of one config, as the grids name them."""
    return re.sub(r"/seed\d+$", "", task.key)


def plan(
    tasks: Sequence[Task],
    measure_cost: Callable[[TrainConfig], RunCost] = measure,
    progress: bool = True,
    records: str | Path | None = None,
) -> list[PlanRow]:
    """One row per config of ``tasks`` (:func:`config_name`); each config measured once (the
    first seed's config stands for the others: seeds change numbers, not sizes); with
    ``records``, what its recorded runs cost (:func:`recorded_costs`)."""
    from tqdm import tqdm

    groups: dict[str, list[tuple[Task, TrainConfig]]] = {}
    for task in tasks:
        groups.setdefault(config_name(task), []).append((task, task_config(task)))
    rows = []
    for name, members in tqdm(groups.items(), desc="measuring", disable=not progress):
        runs = [(cfg, steps_done(task.out) if task.out else 0) for task, cfg in members]
        first = runs[0][0]
        cost = measure_cost(first)
        rows.append(
            PlanRow(
                config=name,
                runs=len(runs),
                steps_left=sum(max(cfg.iterations - done, 0) for cfg, done in runs),
                evals_left=sum(evaluations(cfg, done) for cfg, done in runs),
                cost=cost,
                fresh=sum(1 for _, done in runs if done == 0),
                run_price_s=first.iterations * cost.step_s + evaluations(first, 0) * cost.eval_s,
                recorded_s=recorded_costs(records, name, first) if records else (),
            )
        )
    return rows


def recorded_ratio(rows: Sequence[PlanRow]) -> tuple[float, int]:
    """(What the recorded runs cost over their price, how many runs): summed over the configs
    that have records, so a config with many records weighs as many runs."""
    runs = [(r.recorded_s, r.run_price_s) for r in rows if r.recorded_s and r.run_price_s > 0]
    spent = sum(sum(costs) for costs, _ in runs)
    priced = sum(len(costs) * price for costs, price in runs)
    return (spent / priced if priced else float("nan")), sum(len(c) for c, _ in runs)


def plan_table(rows: Sequence[PlanRow], cores: int) -> str:
    """The plan as markdown: one line per config, the total, and the wall hours on ``cores``
    cores if the runs share them evenly (one torch thread each); where the grid has records,
    what its recorded runs cost against their price, and the total at that ratio."""
    with_records = any(r.recorded_s for r in rows)
    header = (
        "| config | runs left | learning steps left | evaluations left | set-up CPU-s | CPU-s a "
        "learning step | CPU-s an evaluation | CPU hours |"
    )
    lines = [
        header + (" recorded runs: CPU-s a run (x its price) |" if with_records else ""),
        "|---|---|---|---|---|---|---|---|" + ("---|" if with_records else ""),
    ]
    for r in rows:
        c = r.cost
        line = (
            f"| {r.config} | {r.runs} | {r.steps_left} | {r.evals_left} | {c.setup_s:.1f} | "
            f"{c.step_s:.2f} | {c.eval_s:.1f} | {r.cpu_hours:.2f} |"
        )
        if with_records:
            mean = sum(r.recorded_s) / len(r.recorded_s) if r.recorded_s else 0.0
            ratio = f" ({mean / r.run_price_s:.2f}x)" if r.recorded_s and r.run_price_s else ""
            line += f" {len(r.recorded_s)}: {mean:,.0f}{ratio} |" if r.recorded_s else " - |"
        lines.append(line)
    total = sum(r.cpu_hours for r in rows)
    lines.append(
        f"\nIn all: {total:.1f} CPU hours, {sum(r.runs for r in rows)} runs; about "
        f"{total / max(cores, 1):.1f} hours on {cores} cores (a Ray cluster: --ray-address)."
    )
    ratio, recorded = recorded_ratio(rows)
    if recorded:
        lines.append(
            f"The {recorded} recorded runs of these configs cost {ratio:.2f}x their price; at "
            f"that: {total * ratio:.1f} CPU hours, about {total * ratio / max(cores, 1):.1f} "
            f"hours on {cores} cores."
        )
    return "\n".join(lines)
