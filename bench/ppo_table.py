"""The throughput table end to end: train every row x seed, then evaluate on held-out worlds.

    python bench/ppo_table.py --scenario decentralised --layout medium \
        --runs runs/ppo_table_dec_medium --iterations 16 --seeds 0 1 2 --train-ssl --backend ray

Rows (:data:`policies.evaluate_policy.TABLE_ROWS`, identical PPO hyperparameters; only the
method, its initialisation, the wire, memory and a frozen encoder differ): every communication
method (none, scalecomm, dial, aecomm, aecomm-dial, cacl, cacl-dial), SCALE-COMM's message with
the other Phase I encoders (scratch, simclr, moco, swav) frozen or fine-tuned, the token wire,
recurrent (GRU) rows; ``masked`` evaluates the scalecomm runs with every peer masked (no
training of its own). Rows that start from a Phase I encoder share one per objective, read from
``<runs>/ssl/<objective>/checkpoint.pt`` (or ``--ssl-dir``); ``--train-ssl`` first runs
``scalecomm ssl`` on the same world for those the asked rows need. A run whose checkpoint already
has ``--iterations`` is skipped; one with fewer is resumed. Each run is a ``scalecomm train``
command (recorded in its checkpoint and policy file), run by the grid runner
(:mod:`policies.grid`): one after another (``--backend serial``), as Ray tasks on this
machine's cores (``--backend ray``, the default) or on a cluster (``--ray-address``),
``--threads-per-run`` torch threads each (default 1); each run's output goes to ``log.txt`` in
its run folder. Finally ``scalecomm eval --runs <runs> --out <runs>/table`` writes the table with
the reference rows and the paired comparisons (``table.md``, ``table.json``, ``table.png``).
Its "last-quarter gain" column says whether each row had converged: the relative gain of a line
through the last quarter of each run's held-out deliveries (when the runs evaluated as they
trained, ``--set eval_every=4 --set eval_episodes=20``; else their training episodes'), mean
over seeds, "not flat" when a seed gained 1 % or more.

With ``--records results/NAME`` (in git: the machines are replaced between sessions and
``runs/`` goes with them) every run is recorded there as it finishes, after its held-out
evaluation (:mod:`policies.run_archive`; a table cut short by the end of a session keeps the runs
it finished, whichever machine resumes it), runs recorded there with the same ``--iterations`` and
``--set``s are neither trained again nor priced, Phase I is trained only for rows that still
train, and the table is made from the records too (``<records>/table``).

``--plan`` trains nothing: it measures each row for a few learning steps and prints what the
runs still to train will cost in CPU hours (:mod:`policies.cost`); with ``--records``, also
what the recorded runs of each row cost against that price, and the total at their ratio.
"""

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.chdir(ROOT)  # run folders are relative to the repository, on every node
from policies.cli import (  # noqa: E402
    OneLineParser,
    parse,
    refuse_bad_ssl_flags,
    refuse_bad_train_flags,
    returns_code,
)
from policies.evaluate_policy import EVAL_ONLY, EVAL_SEED, TABLE_ROWS  # noqa: E402
from policies.grid import (  # noqa: E402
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
from policies.methods import method_class  # noqa: E402
from policies.ship import TEST_SEED  # noqa: E402
from sim_world.arguments import count  # noqa: E402

ROWS = {key: flags for key, (_, flags) in TABLE_ROWS.items() if key not in EVAL_ONLY}
MAX_EPISODES = TEST_SEED - EVAL_SEED
"""Held-out worlds a table may play: from EVAL_SEED up to the ship test's first world."""
"""row -> the scalecomm train flags of its runs."""


def phase1_of(row: str) -> str:
    """The Phase I objective a row starts from ("" none): its --init, else its method's own."""
    flags = ROWS[row]
    if "--init" in flags:
        init = flags[flags.index("--init") + 1]
        return "" if init == "scratch" else init
    return method_class(flags[flags.index("--method") + 1]).pretrain


def done_iterations(run: Path) -> int:
    ckpt = run / "checkpoint.pt"
    if not ckpt.is_file():
        return 0
    import torch

    return int(torch.load(ckpt, map_location="cpu", weights_only=False)["iteration"])


def world_flags(args) -> list[str]:
    flags = ["--scenario", args.scenario] if args.scenario else []
    return flags + (["--layout", args.layout] if args.layout else [])


def recorded_elsewhere(row: str, seed: int, args) -> bool:
    """Whether ``--records`` holds this run's record, made with the same --iterations and
    --sets (trained on another machine, whose runs/ went with it)."""
    if not args.records:
        return False
    import yaml

    from policies.run_archive import recorded

    settings = [("iterations", args.iterations)]
    settings += [(k, yaml.safe_load(v)) for k, _, v in (o.partition("=") for o in args.set)]
    return recorded(Path(args.records) / row / f"seed{seed}", settings)


def run_command(row: str, seed: int, args) -> list[str] | None:
    run = Path(args.runs) / row / f"seed{seed}"
    have = done_iterations(run)
    if have >= args.iterations or (have == 0 and recorded_elsewhere(row, seed, args)):
        return None
    cmd = ["train", "--out", str(run)]
    cmd += ["--iterations", str(args.iterations), "--no-progress"]
    if have > 0:
        return cmd + ["--resume"]
    cmd += [*ROWS[row], "--seed", str(seed), *world_flags(args)]
    cmd += ["--set", f"threads={threads_per_run(args)}"]  # a --set below may say otherwise
    objective = phase1_of(row)
    if objective:
        cmd += ["--init-ckpt", str(ssl_dir(args) / objective / "checkpoint.pt")]
    for item in args.set:
        cmd += ["--set", item]
    return cmd


def threads_per_run(args) -> int:
    return args.threads_per_run or 1


def ssl_dir(args) -> Path:
    return Path(args.ssl_dir) if args.ssl_dir else Path(args.runs) / "ssl"


def ensure_ssl(args, rows) -> None:
    """Train the Phase I checkpoints ``rows`` need and do not have (one grid, on the same
    world), or say which are missing."""
    methods = sorted({phase1_of(row) for row in rows} - {""})
    missing = []
    for method in methods:
        ckpt = ssl_dir(args) / method / "checkpoint.pt"
        if ckpt.is_file():
            continue
        if not args.train_ssl:
            needing = sorted(r for r in rows if phase1_of(r) == method)
            print(
                f"error: {ckpt} missing (rows {needing} need it): run scalecomm ssl --method "
                f"{method} --out {ckpt.parent}, or pass --train-ssl",
                file=sys.stderr,
            )
            sys.exit(2)
        # --threads-per-run torch threads each (default 1): trainings side by side with torch's
        # default of one thread per core oversubscribe the cores, and OpenMP's spinning then
        # makes each several times slower.
        cmd = ["ssl", "--method", method, "--out", str(ckpt.parent), "--no-progress"]
        cmd += ["--set", f"threads={threads_per_run(args)}", *world_flags(args)]
        missing.append(cmd + [f for item in args.ssl_set for f in ("--set", item)])
    failed = run_commands(missing, args, "phase I")
    if failed:
        sys.exit("error: Phase I training failed:\n" + "\n".join(failed))


def record_as_it_ends(args) -> OnDone:
    """The PPO grid's ``on_done`` with ``--records``: a run that ended is evaluated on the
    table's held-out worlds (cached in its folder, as the table would) and recorded, so a table
    cut short keeps every run it finished; the table made at the end evaluates the rest."""
    from policies.cli import world_overrides
    from policies.evaluate_policy import held_out_kpis
    from policies.run_archive import archive_one
    from sim_world.config import WarehouseConfig

    def ended(task, outcome) -> None:
        if not outcome.ok or args.no_eval:
            return
        run = Path(task.key)
        world = WarehouseConfig.from_dict(world_overrides(args))
        # the table's own rows of this run: its KPIs, and every peer masked for the row
        # (EVAL_ONLY) the table evaluates that way
        for masked in (False, *(True for row in EVAL_ONLY.values() if row == run.parent.name)):
            held_out_kpis(run, world, args.episodes, EVAL_SEED, sample=False, masked=masked)
        item = archive_one(args.runs, args.records, run)
        print(f"{item.run}: {item.why}" + (f" -> {item.record}" if item.record else ""))

    return ended


def run_commands(commands: list[list[str]], args, desc: str, on_done=None) -> list[str]:
    """Run learning commands as one grid (see :mod:`policies.grid`); the failures, one line each.
    Each run's output goes to ``log.txt`` in its folder; each run's time is logged as it ends,
    then ``on_done(task, outcome)`` is called."""
    tasks = []
    for cmd in commands:
        out = cmd[cmd.index("--out") + 1]
        # No grid result kept: whether a run is finished is its checkpoint's iteration count
        # against --iterations (run_command), which a later call may raise.
        tasks.append(Task(out, "policies.cli:timed_command", {"argv": cmd}, log=f"{out}/log.txt"))
    for line in resume_notes([(t.key, t.key) for t in tasks if "--resume" in t.kwargs["argv"]]):
        print(line, file=sys.stderr)
    for task in tasks:
        print("+ scalecomm", " ".join(task.kwargs["argv"]), flush=True)
    timing = Path(args.runs) / "timing.csv"

    def ended(task, outcome) -> None:
        record_timing(timing, [task], {task.key: outcome})
        if on_done is not None:
            on_done(task, outcome)

    outcomes = run_grid(tasks, args.backend, args.ray_address, threads_per_run(args), desc=desc,
                        on_done=ended)  # fmt: skip
    hours, trained = cpu_hours(timing)
    print(f"table: {trained} runs trained, {hours:.2f} CPU hours in all ({timing})", flush=True)
    from policies.cost import spent_line

    print(spent_line(args.runs), flush=True)
    return report(outcomes)


def print_plan(args) -> int:
    """The CPU hours of the PPO runs still to train (:mod:`policies.cost`); the Phase I
    checkpoints still to train are named, not priced (one per objective, shared by its rows)."""
    from policies.cost import plan, plan_table

    tasks = []
    for seed in args.seeds:
        for row in args.rows:
            run = Path(args.runs) / row / f"seed{seed}"
            have = done_iterations(run)
            if have >= args.iterations or (have == 0 and recorded_elsewhere(row, seed, args)):
                continue
            # The run's own flags, Phase I left out: the table trains each objective's encoder
            # once for all its rows, so a run's set-up is not where that cost falls.
            cmd = ["train", "--out", str(run), "--iterations", str(args.iterations)]
            cmd += [*ROWS[row], "--seed", str(seed), *world_flags(args), "--set", "init=scratch"]
            cmd += [f for item in args.set for f in ("--set", item)]
            tasks.append(Task(f"{row}/seed{seed}", "policies.cli:timed_command", {"argv": cmd},
                              str(run)))  # fmt: skip
    print(plan_table(plan(tasks, records=args.records), os.cpu_count() or 1))
    methods = sorted({phase1_of(row) for row in args.rows} - {""})
    missing = [m for m in methods if not (ssl_dir(args) / m / "checkpoint.pt").is_file()]
    if missing:
        print(f"Phase I checkpoints still to train (not priced above): {', '.join(missing)}")
    print("Not priced: the held-out evaluation of the table (scalecomm eval) after the runs.")
    return 0


def refuse_bad_input(parser, args) -> None:
    """What would fail once the grid had started, refused first (one ``error:`` line, exit 2):
    every row's flags, the world and the ``--set``s must make a config, the Phase I sets an
    SSLConfig, the held-out worlds stay below the ship test's. A row or seed given twice is one
    run; the masked row brings the scalecomm runs it evaluates."""
    refuse_bad_grid_arguments(parser, args)
    if args.episodes > MAX_EPISODES:
        parser.error(f"--episodes {args.episodes} is more than the {MAX_EPISODES:,} held-out "
                     "worlds")  # fmt: skip
    args.seeds = list(dict.fromkeys(args.seeds))
    if "masked" in args.rows and "scalecomm" not in args.rows:
        args.rows.append("scalecomm")
    args.rows = list(dict.fromkeys(r for r in args.rows if r in ROWS))
    for row in args.rows:
        flags = [*ROWS[row], *world_flags(args), "--iterations", str(args.iterations)]
        refuse_bad_train_flags(parser, flags + [f for item in args.set for f in ("--set", item)])
    refuse_bad_ssl_flags(parser, args.ssl_set)


@returns_code
def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", help="scenario profile (default: the default world)")
    parser.add_argument("--layout", help="layout preset (default: the scenario's)")
    parser.add_argument("--ssl-dir", help="Phase I checkpoints (default: <runs>/ssl)")
    parser.add_argument("--runs", default="runs/ppo_table")
    rows = [*ROWS, *EVAL_ONLY]
    default = [r for r in rows if not r.endswith("-gru")]  # the recurrent rows on request
    parser.add_argument("--rows", nargs="+", default=default, choices=rows)
    parser.add_argument("--seeds", nargs="+", type=count(0), default=[0, 1, 2])
    parser.add_argument("--iterations", type=count(1), default=20)
    parser.add_argument(
        "--episodes", type=count(1), default=20,
        help=f"held-out worlds (seeds {EVAL_SEED}.., at most {MAX_EPISODES:,}: the ship test's "
        "worlds come next)",
    )  # fmt: skip
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="TrainConfig override for every run (identical hyperparameters)",
    )  # fmt: skip
    parser.add_argument(
        "--ssl-set", action="append", default=[], metavar="KEY=VALUE",
        help="SSLConfig override for the Phase I trainings of --train-ssl",
    )  # fmt: skip
    parser.add_argument("--steps", type=count(1), default=300, help="held-out episode length")
    parser.add_argument("--train-ssl", action="store_true")
    parser.add_argument("--no-eval", action="store_true")
    parser.add_argument(
        "--plan", action="store_true",
        help="train nothing: measure each row for a few learning steps and print what the runs "
        "still to train will cost, in CPU hours (policies.cost); with --records, also what "
        "the recorded runs cost against that price",
    )  # fmt: skip
    parser.add_argument(
        "--records", metavar="DIR",
        help="records of finished runs (results/NAME, in git): runs recorded there with the "
        "same --iterations and --sets are not trained again, every run finished here is "
        "recorded there after its held-out evaluation, and the table is made from them too "
        "(<records>/table)",
    )  # fmt: skip
    add_grid_arguments(parser)
    args = parse(parser, argv)
    refuse_bad_input(parser, args)
    if args.plan:
        return print_plan(args)
    if args.records and Path(args.records).resolve() == Path(args.runs).resolve():
        parser.error("--records must not be the runs' own root")
    # seed-major order: every row gets its first seed before any row gets its second
    planned = [(row, c) for seed in args.seeds for row in args.rows
               if (c := run_command(row, seed, args))]  # fmt: skip
    ensure_ssl(args, [row for row, c in planned if "--resume" not in c])  # new runs only
    recording = record_as_it_ends(args) if args.records else None
    for line in run_commands([c for _, c in planned], args, "ppo runs", recording):
        print(line, file=sys.stderr)
    if args.no_eval:
        return 0
    from policies.cli import eval_main

    evaluate = ["--episodes", str(args.episodes), "--steps", str(args.steps), *world_flags(args)]
    code = 0
    if Path(args.runs).is_dir():  # the runs trained here: their held-out KPIs, cached
        code = eval_main(["--runs", args.runs, *evaluate, "--out", str(Path(args.runs) / "table")])
    if not args.records or code:
        return code
    from policies.run_archive import archive

    for item in archive(args.runs, args.records) if Path(args.runs).is_dir() else ():
        print(f"{item.run}: {item.why}" + (f" -> {item.record}" if item.record else ""))
    return eval_main(
        ["--runs", args.records, *evaluate, "--out", str(Path(args.records) / "table")]
    )


if __name__ == "__main__":
    sys.exit(main())
