"""The benchmark figure end to end: every (benchmark, method, seed) run, then the figure and table.

    python bench/marl_figure.py [--seeds 0 1 2 3 4] [--runs runs/marl]
                                [--backend ray|serial] [--ray-address ADDR] [--threads-per-run 1]
                                [--out RUNS/figure.png] [--table RUNS/table.md]

The runs are one grid of the project's grid runner (:mod:`policies.grid`), as every table's:
``--backend ray`` (the default) trains as Ray tasks on this machine's cores (2 here: two
trainings at a time, about half the wall time) or on the cluster at ``--ray-address``,
``--backend serial`` one after another in this process. Each run's output goes to its
``log.txt``. Each run is what ``scalecomm train --env E --method M --seed S [--recurrent]``
does, writing ``runs/marl/E/M/seedS/`` (``M-gru`` with ``--recurrent``). A run that finished
(its ``grid_result.json``) is skipped; a run cut short (a checkpoint, no result: the session
ended) resumes from its checkpoint, and says so when other code trained its first part. So the
matrix resumes across sessions where it stopped; a failed run is retried once, then reported
without stopping the others. Seeds are the outer loop, so a matrix cut short still has every
method at the same number of seeds. Wall and CPU time per run go to ``runs/marl/timing.csv``;
each call prints the CPU hours the figure has cost so far. With ``--records results/NAME``
every run is also recorded there as it finishes (:mod:`policies.run_archive`, in git: the
machines are replaced between sessions and ``runs/`` goes with them; a call cut short keeps the
runs it finished), runs recorded there with the same
budget and ``--set``s are not trained again, and the figure is drawn from the records. Bad
arguments (an unknown env or
method, a budget below 1): one ``error:`` line, exit 2, nothing started. ``--plan`` trains
nothing: it measures each (benchmark, method) for a few learning steps and prints what the runs
still to train will cost in CPU hours, and in hours on this machine's cores
(:mod:`policies.cost`); with ``--records``, also what the recorded runs of each config cost
against that price, and the total at their ratio.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from policies.benchmarks import FIGURE_ENVS, MEMORY, SEEDS, matrix, run_dir  # noqa: E402
from policies.cli import (  # noqa: E402
    OneLineParser,
    figure_main,
    parse,
    refuse_bad_train_flags,
    returns_code,
)
from policies.cost import plan, plan_table, spent_line  # noqa: E402
from policies.grid import (  # noqa: E402
    RESULT_FILE,
    OnDone,
    Task,
    add_grid_arguments,
    cpu_hours,
    record_timing,
    refuse_bad_grid_arguments,
    report,
    resume_notes,
    run_grid,
)
from policies.methods import FIGURE_METHODS, METHODS  # noqa: E402
from sim_world.arguments import count  # noqa: E402


def grid_tasks(
    runs: Path, envs, methods, seeds, iterations=None, sets=(), threads: int = 1,
    memory: str = "none", records: Path | None = None,
) -> list[Task]:  # fmt: skip
    """The runs still to train, seeds outermost. A run is finished when the grid recorded its
    result, or when ``records`` holds its record made with the same budget and ``--set``s
    (:func:`policies.run_archive.recorded`: trained on another machine); one with only a
    checkpoint was cut short (a session ended) and resumes from it."""
    import yaml

    from policies.benchmarks import ITERATIONS
    from policies.run_archive import recorded

    tasks = []
    suffix = "" if memory == "none" else f"-{memory}"
    overrides = [(k, yaml.safe_load(v)) for k, _, v in (o.partition("=") for o in sets)]
    for env, method, seed in matrix(envs, methods, seeds):
        out = run_dir(runs, env, method + suffix, seed)
        if (out / RESULT_FILE).is_file():
            continue
        settings = [("iterations", iterations or ITERATIONS[env]), *overrides]
        if records is not None and recorded(run_dir(records, env, method + suffix, seed), settings):
            continue
        argv = ["train", "--env", env, "--method", method, "--seed", str(seed), "--out", str(out)]
        argv += ["--no-progress", "--set", f"threads={threads}"]
        if memory != "none":
            argv += ["--recurrent", memory]
        if iterations is not None:
            argv += ["--iterations", str(iterations)]
        for override in sets:
            argv += ["--set", override]
        key, log = f"{env}/{method}{suffix}/seed{seed}", str(out / "log.txt")
        tasks.append(Task(key, "policies.cli:timed_command", {"argv": argv}, str(out), log=log))
    return tasks


def record_as_it_ends(runs: Path, records: Path | None, episodes: int) -> OnDone:
    """The grid's ``on_done``: each run as it ends, its time in ``<runs>/timing.csv`` and,
    with ``records``, its record (scored on ``episodes`` held-out episodes first), so a figure
    cut short keeps every run it finished, whichever machine resumes it."""
    from policies.run_archive import archive_one

    def ended(task, outcome) -> None:
        record_timing(runs / "timing.csv", [task], {task.key: outcome})
        if records is not None and outcome.ok:
            item = archive_one(runs, records, task.out, [episodes])
            print(f"{item.run}: {item.why}" + (f" -> {item.record}" if item.record else ""))

    return ended


@returns_code
def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", default="runs/marl", help="root of the run directories")
    parser.add_argument("--seeds", type=count(0), nargs="+", default=list(SEEDS))
    parser.add_argument("--envs", nargs="+", default=list(FIGURE_ENVS), choices=FIGURE_ENVS)
    parser.add_argument(
        "--methods", nargs="+", default=list(FIGURE_METHODS), choices=list(METHODS),
        help="the figure's six by default; any registered method (dial: the anchors' CommNet-style "
        "differentiable channel)",
    )  # fmt: skip
    parser.add_argument(
        "--iterations", type=count(1), help="learning steps per run (default: each benchmark's "
        "budget)",
    )  # fmt: skip
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="override a training config field in every run (as scalecomm train --set)",
    )  # fmt: skip
    # Both follow --runs by default, so no call overwrites another grid's figure or a figure
    # that docs/ keeps (docs/marl_benchmarks.png is the former protocol's, kept as history).
    parser.add_argument("--out", help="figure PNG (default: RUNS/figure.png)")
    parser.add_argument("--table", help="markdown table (default: RUNS/table.md)")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    parser.add_argument(
        "--recurrent", choices=["none", "gru", "lstm"], default=MEMORY,
        help="the policies' memory (none: feed-forward, in runs named without a suffix)",
    )  # fmt: skip
    parser.add_argument(
        "--message-worth", action="store_true",
        help="the table also gives each seed's messages' worth (scalecomm figure --message-worth)",
    )  # fmt: skip
    parser.add_argument(
        "--plan", action="store_true",
        help="train nothing: measure each config for a few learning steps and print what the "
        "runs still to train will cost, in CPU hours (policies.cost); with --records, also "
        "what the recorded runs cost against that price",
    )  # fmt: skip
    parser.add_argument(
        "--records", metavar="DIR",
        help="records of finished runs (results/NAME, in git): runs recorded there with the "
        "same settings are not trained again, every run finished here is recorded there "
        "(scalecomm archive), and the figure is drawn from them",
    )  # fmt: skip
    parser.add_argument(
        "--record-episodes", type=count(), default=10_000, metavar="N",
        help="with --records: also score each final policy on N held-out episodes (default "
        "10,000, what `scalecomm anchors --episodes` reads)",
    )  # fmt: skip
    add_grid_arguments(parser)
    args = parse(parser, argv)
    refuse_bad_grid_arguments(parser, args)
    # a value given twice is one run, not two grid tasks of one key
    args.envs, args.methods, args.seeds = (
        list(dict.fromkeys(values)) for values in (args.envs, args.methods, args.seeds)
    )
    for env, method, _ in matrix(args.envs, args.methods, args.seeds[:1]):
        flags = ["--env", env, "--method", method]
        flags += ["--recurrent", args.recurrent] if args.recurrent != "none" else []
        flags += ["--iterations", str(args.iterations)] if args.iterations else []
        refuse_bad_train_flags(parser, flags + [f for item in args.set for f in ("--set", item)])
    runs, threads = Path(args.runs), args.threads_per_run or 1
    args.out = args.out or str(runs / "figure.png")
    args.table = args.table or str(runs / "table.md")
    records = Path(args.records) if args.records else None
    if records is not None and records.resolve() == runs.resolve():
        parser.error("--records must not be the runs' own root")
    memory = args.recurrent
    tasks = grid_tasks(
        runs, args.envs, args.methods, args.seeds, args.iterations, args.set, threads, memory,
        records,
    )  # fmt: skip
    if args.plan:
        rows = plan(tasks, progress=not args.no_progress, records=records)
        print(plan_table(rows, os.cpu_count() or 1))
        return 0
    for line in resume_notes([(t.key, t.out) for t in tasks]):
        print(line, file=sys.stderr)
    timing = runs / "timing.csv"
    outcomes = run_grid(
        tasks, args.backend, args.ray_address, threads, progress=not args.no_progress,
        desc="marl figure runs", on_done=record_as_it_ends(runs, records, args.record_episodes),
    )  # fmt: skip
    hours, trained = cpu_hours(timing)
    print(f"figure: {trained} runs trained, {hours:.2f} CPU hours in all ({timing})")
    print(spent_line(runs))
    failures = report(outcomes)
    for line in failures:
        print(line, file=sys.stderr)
    if records is not None and runs.is_dir():
        from policies.run_archive import archive

        for item in archive(runs, records, [args.record_episodes]):
            print(f"{item.run}: {item.why}" + (f" -> {item.record}" if item.record else ""))
    drawn = records if records is not None else runs
    figure = ["--runs", str(drawn), "--out", args.out, "--table", args.table, "--envs", *args.envs]
    if memory != "none":
        figure += ["--methods", *(f"{m}-{memory}" for m in args.methods)]
    else:
        figure += ["--methods", *args.methods]
    if args.message_worth:
        figure.append("--message-worth")
    return figure_main(figure) or (1 if failures else 0)


if __name__ == "__main__":
    raise SystemExit(main())
