"""The command lines of the learning library: ``scalecomm VERB`` = ``python -m policies VERB``.

    train       train any method on any env (Phase I if asked, then PPO)    policies.trainer
    ssl         Phase I self-supervised message learning alone (warehouse)  policies.ssl
    eval-repr   the representation-metrics table over methods and seeds     policies.eval_repr
    eval        held-out throughput of policies: the throughput table       policies.evaluate_policy
    export      a warehouse run's checkpoint as a TorchScript policy file   policies.export
    figure      the grid benchmarks' figure and table from their runs       policies.figure

This module only parses arguments, calls the library and prints; the library modules hold no
argument parsing (so nothing below imports this module). Bad input is one ``error:`` line on
stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import functools
import shlex
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from policies.grid import add_grid_arguments
from sim_world.arguments import count  # noqa: F401 - the verbs' argparse type, re-exported
from sim_world.config import WarehouseConfig, world_config
from sim_world.config_io import config_from_dict, config_to_dict, load_config
from sim_world.layout import LayoutError

if TYPE_CHECKING:
    from policies.ssl import SSLConfig
    from policies.train_config import TrainConfig


class OneLineParser(argparse.ArgumentParser):
    """argparse with its complaints as one ``error:`` line (exit code 2), not usage + error."""

    def error(self, message: str) -> NoReturn:
        print(f"error: {message}", file=sys.stderr)
        raise _ArgumentsDone(2)


class _ArgumentsDone(Exception):
    """parse_args ended the command (--help, or bad arguments): its exit code."""

    def __init__(self, code: int):
        super().__init__(code)
        self.code = code


def parse(parser: argparse.ArgumentParser, argv) -> argparse.Namespace:
    """``parser.parse_args(argv)``; --help and bad arguments raise :class:`_ArgumentsDone` with
    the exit code (0 and 2) instead of exiting the interpreter, so every verb returns one."""
    try:
        return parser.parse_args(argv)
    except SystemExit as done:
        raise _ArgumentsDone(int(done.code or 0)) from None


def returns_code(verb: Callable[..., int]) -> Callable[..., int]:
    """A verb's main that returns 0 after --help and 2 after bad arguments."""

    @functools.wraps(verb)
    def run(*args, **kwargs) -> int:
        try:
            return verb(*args, **kwargs)
        except _ArgumentsDone as done:
            return done.code

    return run


def add_world_arguments(parser: argparse.ArgumentParser, steps: int | None = None) -> None:
    """--scenario, --layout and --steps: which warehouse (see sim_world.config.load_scenario)."""
    parser.add_argument("--scenario", help="scenario profile name or WarehouseConfig YAML")
    parser.add_argument("--layout", help="layout preset or YAML (overrides the scenario's)")
    parser.add_argument("--steps", type=count(), default=steps, help="decision steps per episode")


def world_overrides(args: argparse.Namespace) -> dict:
    """The WarehouseConfig (as a dict) that --scenario / --layout / --steps describe."""
    return config_to_dict(world_config(args.scenario, args.layout, args.steps))


def _add_override_arguments(parser: argparse.ArgumentParser, example: str) -> None:
    parser.add_argument("--config", help="YAML file of config fields")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"override a config field, e.g. --set {example} (repeatable)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar")


def _quoted(key: str, value) -> str:
    # Strings are quoted: YAML would read an unquoted `off` as false.
    return f"{key}={value!r}" if isinstance(value, str) else f"{key}={value}"


def say_collecting(data) -> None:
    """One line before the silent part of Phase I: building the replay buffer."""
    if data.source == "sim":
        print(
            f"Phase I data: {data.episodes} + {data.eval_episodes} held-out {data.policy} episodes "
            f"of {data.world.episode_steps} steps on {data.world.layout} (about a minute on "
            "2 cores; cached with --set data.cache_dir=DIR)...",
            flush=True,
        )
    else:
        print(f"Phase I data: reading {data.path} ...", flush=True)


def _run(fn: Callable[[], int]) -> int:
    """Run a command body; the errors a user can cause become one line and exit code 2."""
    try:
        return fn()
    except (ValueError, FileNotFoundError, LayoutError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


# --------------------------------------------------------------------------- Phase I


def add_ssl_arguments(parser: argparse.ArgumentParser) -> None:
    """The SSLConfig flags shared by ``ssl`` and ``eval-repr``."""
    from policies.ssl import ABLATIONS

    _add_override_arguments(parser, "loss.tau=0.2")
    parser.add_argument(
        "--ablation",
        action="append",
        default=[],
        choices=sorted(ABLATIONS),
        help="SCALE-COMM ablation (repeatable)",
    )
    parser.add_argument("--epochs", type=count(), help="SSL epochs")
    parser.add_argument("--seed", type=int, help="training seed")
    add_world_arguments(parser)


def ssl_config_from_args(args: argparse.Namespace, extra: Sequence[str] = ()) -> SSLConfig:
    from policies.ssl import ABLATIONS, SSLConfig

    overrides = list(extra)
    for name in args.ablation:
        overrides += ABLATIONS[name]
    overrides += args.set
    for key, value in (("epochs", args.epochs), ("seed", args.seed)):
        if value is not None:
            overrides.append(f"{key}={value}")
    if args.no_progress:
        overrides.append("progress=false")
    base = None
    if args.scenario or args.layout or args.steps:
        world = world_overrides(args)
        if not args.steps:
            world["episode_steps"] = SSLConfig().data.world.episode_steps
        base = {"data": {"world": world}}
    return load_config(SSLConfig, args.config, overrides, base=base)


@returns_code
def ssl_main(argv: Sequence[str] | None = None, prog: str = "scalecomm ssl") -> int:
    """Train one Phase I method and write its checkpoint, losses and plot."""
    from policies.ssl import train, write_outputs
    from policies.ssl_methods import METHODS

    parser = OneLineParser(prog=prog, description=ssl_main.__doc__)
    parser.add_argument("--method", choices=sorted(METHODS), help="overrides the config's method")
    parser.add_argument("--out", default="runs/ssl", help="output directory")
    parser.add_argument(
        "--overwrite", action="store_true", help="replace the checkpoint OUT holds already"
    )
    add_ssl_arguments(parser)
    args = parse(parser, argv)

    def body() -> int:
        cfg = ssl_config_from_args(args, [f"method={args.method}"] if args.method else [])
        if args.ablation and cfg.method != "scalecomm":
            parser.error("--ablation applies to --method scalecomm only")
        if (Path(args.out) / "checkpoint.pt").exists() and not args.overwrite:
            raise ValueError(
                f"{args.out} holds a Phase I checkpoint already; pass --overwrite to replace "
                "it, or another --out"
            )
        say_collecting(cfg.data)
        result = train(cfg)
        out = write_outputs(result, args.out)
        last = result.history[-1]
        print(
            f"{cfg.method}: {cfg.epochs} epochs, final loss {last['loss/total']:.4f}, "
            f"{result.seconds_per_epoch:.2f} s/epoch -> {out}"
        )
        return 0

    return _run(body)


@returns_code
def eval_repr_main(argv: Sequence[str] | None = None, prog: str = "scalecomm eval-repr") -> int:
    """Train every Phase I variant over seeds and write the representation-metrics table."""
    from policies.eval_repr import VARIANTS, run_table, write_table

    parser = OneLineParser(prog=prog, description=eval_repr_main.__doc__)
    parser.add_argument("--out", default="runs/ssl_table", help="output directory")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds")
    parser.add_argument(
        "--variants",
        nargs="+",
        default=list(VARIANTS),
        choices=list(VARIANTS),
        help="rows of the table",
    )
    parser.add_argument("--metric-seed", type=int, default=0, help="seed of eval views / k-means")
    parser.add_argument("--probe-fraction", type=float, default=0.7, help="probe train episodes")
    parser.add_argument(
        "--resume", action="store_true",
        help="keep the seeds finished before (their seeds/seedN/grid_result.json)",
    )  # fmt: skip
    parser.add_argument("--no-runs", action="store_true", help="do not keep per-run outputs")
    parser.add_argument("--command", default="", help="command line to print under the table")
    add_ssl_arguments(parser)
    add_grid_arguments(parser)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse(parser, argv)
    if args.ablation:
        parser.error("--ablation is not used here: the ablations are rows of the table")

    def body() -> int:
        base = ssl_config_from_args(args)
        say_collecting(base.data)
        out = Path(args.out)
        records = run_table(
            base,
            args.seeds,
            args.variants,
            out,
            args.metric_seed,
            args.probe_fraction,
            resume=args.resume,
            keep_runs=not args.no_runs,
            backend=args.backend,
            ray_address=args.ray_address,
            threads=args.threads_per_run,
        )
        command = args.command or "scalecomm eval-repr " + shlex.join(argv)
        print(write_table(records, out, command))
        return 0

    return _run(body)


def run_command(argv: list[str]) -> int:
    """A grid task (:mod:`policies.grid`) that runs one learning command in-process, e.g.
    ``["train", "--out", ...]`` (what ``scalecomm train ...`` runs); a non-zero exit is an
    error. A training run that finds a checkpoint in its ``--out`` is a retry of one that failed
    after saving it: it resumes (as written, it would be refused for holding a run already)."""
    argv = list(argv)
    if argv[0] == "train" and "--resume" not in argv and "--out" in argv:
        out = argv[argv.index("--out") + 1]
        if (Path(out) / "checkpoint.pt").exists():
            keep = ["--out", out] + [f for f in ("--no-progress",) if f in argv]
            if "--iterations" in argv:
                keep += ["--iterations", argv[argv.index("--iterations") + 1]]
            argv = ["train", *keep, "--resume"]
    code = COMMANDS[argv[0]](argv[1:], prog=f"scalecomm {argv[0]}")
    if code:
        raise RuntimeError(f"scalecomm {' '.join(argv[:1])} exited with {code}")
    return code


def timed_command(argv: list[str]) -> dict:
    """:func:`run_command`, returning its wall time and the CPU time of this process while it
    ran (every thread: what a run costs on a shared machine; what a figure's grid records)."""
    import time

    tic, cpu = time.perf_counter(), time.process_time()
    run_command(argv)
    return {"wall_s": time.perf_counter() - tic, "cpu_s": time.process_time() - cpu}


# --------------------------------------------------------------------------- training


def train_parser(prog: str = "scalecomm train") -> argparse.ArgumentParser:
    from policies.envs import ENVS
    from policies.memory import MEMORIES
    from policies.methods import METHODS, WIRE_FORMS
    from policies.train_config import INITS

    parser = OneLineParser(
        prog=prog,
        description=train_main.__doc__,
        epilog=f"envs: {', '.join(ENVS)}. methods: {', '.join(METHODS)}.",
    )
    parser.add_argument(
        "--env", metavar="ENV", help=f"one of {', '.join(ENVS)} (default warehouse)"
    )
    parser.add_argument("--method", metavar="METHOD", help=f"one of {', '.join(METHODS)} "
                        "(default scalecomm)")  # fmt: skip
    parser.add_argument(
        "--recurrent", choices=[m for m in MEMORIES if m != "none"], nargs="?", const="gru",
        help="a recurrent policy: --recurrent (a GRU) or --recurrent lstm",
    )  # fmt: skip
    parser.add_argument("--init", choices=INITS, help="encoder initialisation (default: the "
                        "method's own Phase I; SCALE-COMM's, none for the others)")  # fmt: skip
    parser.add_argument("--init-ckpt", help="warehouse: a scalecomm ssl checkpoint to start from "
                        "instead of running Phase I")  # fmt: skip
    parser.add_argument("--wire", choices=WIRE_FORMS, help="wire form (default: the method's)")
    parser.add_argument("--seed", type=count(0), help="training seed (default 0)")
    parser.add_argument("--iterations", type=count(), help="PPO iterations")
    parser.add_argument("--out", help="run directory (default runs/train/ENV/METHOD[-gru]/seedN)")
    parser.add_argument("--freeze-encoder", action="store_true", help="keep f_theta and W_m fixed")
    parser.add_argument("--resume", action="store_true", help="continue OUT/checkpoint.pt")
    parser.add_argument(
        "--rollout-workers", type=count(0), metavar="N",
        help="collect each iteration's rollout on N Ray actors, the copies split between them "
        "(default 0: here; policies.rollout_workers)",
    )  # fmt: skip
    parser.add_argument(
        "--ray-address", help="with --rollout-workers: the Ray cluster ('auto' on a node of it, "
        "or HEAD_IP:6379; default: a local Ray with this machine's cores)",
    )  # fmt: skip
    _add_override_arguments(parser, "lr=3e-4")
    add_world_arguments(parser)
    return parser


def train_config_from_args(args: argparse.Namespace) -> TrainConfig:
    from policies.benchmarks import EVAL_EVERY, ITERATIONS, PROTOCOL
    from policies.train_config import make_config

    env, method = args.env or "warehouse", args.method or "scalecomm"
    overrides: list[str] = list(PROTOCOL.get(env, ()))  # a figure benchmark's settings
    if env in ITERATIONS:  # ... its evaluation cadence, whatever the budget, and its budget
        overrides.append(f"eval_every={EVAL_EVERY[env]}")
        if args.iterations is None:
            overrides.append(f"iterations={ITERATIONS[env]}")
    for key, value in (
        ("init", args.init), ("init_ckpt", args.init_ckpt), ("wire", args.wire),
        ("seed", args.seed), ("iterations", args.iterations), ("policy.memory", args.recurrent),
        ("rollout_workers", args.rollout_workers),
    ):  # fmt: skip
        if value is not None:
            overrides.append(_quoted(key, value))
    if args.freeze_encoder:
        overrides.append("freeze_encoder=true")
    if args.no_progress:
        overrides.append("progress=false")
    overrides += args.set
    base = None
    if args.scenario or args.layout or args.steps:
        if env != "warehouse":
            raise ValueError(
                f"--scenario / --layout / --steps are warehouse options; {env} is a grid"
            )
        base = {"world": world_overrides(args)}
    return make_config(env, method, args.config, overrides, base=base)


def refuse_bad_train_flags(parser: argparse.ArgumentParser, argv: Sequence[str]) -> None:
    """A grid's check before it starts anything: the ``scalecomm train`` flags of one of its
    runs must make a config (known ``--set`` keys and values, a known world), or the grid is
    refused in one ``error:`` line (exit 2) instead of starting runs that all fail."""
    try:
        train_config_from_args(parse(train_parser(), list(argv)))
    except (ValueError, LayoutError) as err:
        parser.error(str(err))


def refuse_bad_ssl_flags(parser: argparse.ArgumentParser, sets: Sequence[str]) -> None:
    """As :func:`refuse_bad_train_flags`, for the Phase I ``--set``s a table passes on."""
    from policies.ssl import SSLConfig

    try:
        load_config(SSLConfig, None, list(sets))
    except ValueError as err:
        parser.error(str(err))


def default_run_dir(cfg) -> Path:
    suffix = f"-{cfg.policy.memory}" if cfg.recurrent else ""
    return Path("runs/train") / cfg.env / f"{cfg.method}{suffix}" / f"seed{cfg.seed}"


@returns_code
def train_main(argv: Sequence[str] | None = None, prog: str = "scalecomm train") -> int:
    """Train one communication method on one env: the method's Phase I (if any), then PPO; on
    the warehouse, export the TorchScript policy the ROS agents run."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = train_parser(prog)
    args = parse(parser, argv)

    def body() -> int:
        from policies.trainer import train

        if args.resume:
            return _resume(args, argv)
        cfg = train_config_from_args(args)
        if args.ray_address:
            if cfg.rollout_workers < 1:
                raise ValueError("--ray-address needs --rollout-workers N (N >= 1)")
            from policies.grid import connect_ray

            connect_ray(args.ray_address)
        out = Path(args.out) if args.out else default_run_dir(cfg)
        if (out / "checkpoint.pt").exists():
            raise ValueError(
                f"{out} holds a run already; pass --resume to continue it, or another --out"
            )
        print(
            f"train: {cfg.env} {cfg.method} ({cfg.policy.memory}) seed {cfg.seed} -> {out}",
            flush=True,
        )
        state = train(cfg, out, command="scalecomm train " + shlex.join(argv))
        _say_done(state, out)
        return 0

    return _run(body)


def _resume(args: argparse.Namespace, argv: list[str]) -> int:
    """``train --resume --out RUN [--iterations N]``: continue a run as it was configured."""
    from policies.checkpoint import config_of, load_checkpoint
    from policies.trainer import train

    if not args.out:
        raise ValueError("--resume needs --out RUN_DIR (the run to continue)")
    settings = [a for a in ("env", "method", "init", "init_ckpt", "wire", "seed", "config",
                            "scenario", "layout", "steps", "rollout_workers")
                if getattr(args, a) is not None and getattr(args, a) is not False]  # fmt: skip
    if settings or args.set or args.freeze_encoder:
        flag = settings[0].replace("_", "-") if settings else "set"
        raise ValueError(f"a resumed run keeps its configuration; drop --{flag}")
    ckpt = load_checkpoint(Path(args.out) / "checkpoint.pt")
    cfg = config_of(ckpt)
    if args.recurrent and args.recurrent != cfg.policy.memory:
        raise ValueError(
            f"{args.out} is a {cfg.policy.memory} run, not {args.recurrent}; drop --recurrent"
        )
    iterations = args.iterations or cfg.iterations
    if args.ray_address:
        if cfg.rollout_workers < 1:
            raise ValueError("--ray-address needs a run with rollout workers")
        from policies.grid import connect_ray

        connect_ray(args.ray_address)
    state = train(
        config_of(ckpt, {"iterations": iterations, "progress": not args.no_progress}),
        args.out, resume=True, command="scalecomm train " + shlex.join(argv),
    )  # fmt: skip
    _say_done(state, Path(args.out))
    return 0


def _say_done(state, out: Path) -> None:
    last = state.history[-1] if state.history else {}
    metric = state.spec.metric
    shown = last.get(f"eval/{metric}", last.get(f"charts/{metric}", float("nan")))
    print(
        f"train {state.cfg.env} {state.cfg.method}: {state.iteration} iterations, "
        f"{state.global_step} env steps, {metric} {shown:.3g} -> {out}"
    )


@returns_code
def eval_main(argv: Sequence[str] | None = None, prog: str = "scalecomm eval") -> int:
    """Held-out throughput of TorchScript policies and of PPO runs: the throughput table."""
    from policies import evaluate_policy as ev

    parser = OneLineParser(prog=prog, description=eval_main.__doc__)
    parser.add_argument("--runs", help="directory of PPO runs <row>/seed<N>/checkpoint.pt")
    parser.add_argument(
        "--policy",
        action="append",
        default=[],
        help="evaluate a TorchScript policy file (repeatable)",
    )
    add_world_arguments(parser, steps=300)
    parser.add_argument("--episodes", type=count(), default=20, help="held-out episodes")
    parser.add_argument("--seed", type=int, default=ev.EVAL_SEED, help="first held-out world seed")
    parser.add_argument("--out", help="write <out>.md, <out>.json and <out>.png")
    parser.add_argument("--no-reference", action="store_true", help="skip random..oracle rows")
    parser.add_argument(
        "--against", metavar="DIR",
        help="with --runs: also pair each row with the same row of the runs (or records) under "
        "DIR, world by world: e.g. the same table at half the budget",
    )  # fmt: skip
    parser.add_argument(
        "--token",
        action="store_true",
        help="--policy files: exchange prototype ids (codebook rows) instead of messages, "
        "whatever mode the policy was trained in",
    )
    parser.add_argument(
        "--sample", action="store_true", help="learned policies sample their actions"
    )
    parser.add_argument(
        "--mask-peers", action="store_true", help="--policy files: no robot hears a peer"
    )
    parser.add_argument(
        "--threads",
        type=count(),
        default=1,
        help="torch threads (default 1: the policies are small; two evaluations at one thread "
        "per core shared two cores at 145 s per run, at one thread each at 3.5 s)",
    )
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse(parser, argv)
    if not args.runs and not args.policy:
        parser.error("give --runs DIR and/or --policy FILE")
    if args.against:
        against = Path(args.against)
        rows = [key for key, _ in ev.LEARNED_ROWS if (against / key).is_dir()]
        if not args.runs or not rows or against.resolve() == Path(args.runs).resolve():
            parser.error(
                f"--against {args.against}: needs --runs and another directory of runs "
                "(<row>/seed<N>/ folders)"
            )

    def body() -> int:
        import torch

        torch.set_num_threads(args.threads)
        world = WarehouseConfig.from_dict(world_overrides(args))
        for path in args.policy:
            kpis = ev.evaluate_policy_file(
                path, world, args.episodes, args.seed, args.sample,
                True if args.token else None, args.mask_peers,
            )  # fmt: skip
            s = ev.summarise_kpis(kpis)
            print(
                f"{path}: deliveries {s['deliveries'][0]:.2f} ± {s['deliveries'][1]:.2f}, "
                f"unassigned {s['unassigned_pct'][0]:.2f} %, conflicts "
                f"{s['conflicts'][0]:.2f} ({args.episodes} episodes, seeds {args.seed}+)"
            )
        if args.runs:
            command = "scalecomm eval " + shlex.join(argv)
            out = Path(args.out) if args.out else None
            print(
                ev.write_table(
                    Path(args.runs),
                    world,
                    args.episodes,
                    args.seed,
                    command,
                    args.sample,
                    not args.no_reference,
                    out,
                    Path(args.against) if args.against else None,
                )
            )
        return 0

    return _run(body)


@returns_code
def export_main(argv: Sequence[str] | None = None, prog: str = "scalecomm export") -> int:
    """Write a warehouse run's policy as a TorchScript policy file (with its layout)."""
    from policies.export import DEFAULT_POLICY_DIR, load_policy
    from policies.memory import MEMORIES
    from policies.methods import METHODS

    parser = OneLineParser(prog=prog, description=export_main.__doc__)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--ckpt", help="training checkpoint (scalecomm train output)")
    source.add_argument(
        "--untrained", action="store_true",
        help="a randomly initialised policy for the world of --scenario / --layout: to run the "
        "ROS stack on a layout no policy was trained for yet (its metadata says untrained)",
    )  # fmt: skip
    parser.add_argument("--out", required=True, help="TorchScript policy file to write")
    parser.add_argument("--command", help="training command to record (default: the run's)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing file")
    parser.add_argument("--seed", type=int, default=0, help="--untrained: initialisation seed")
    parser.add_argument("--method", choices=list(METHODS), default="scalecomm",
                        help="--untrained: the method")  # fmt: skip
    parser.add_argument("--memory", choices=MEMORIES, default="none", help="--untrained: memory")
    add_world_arguments(parser)
    args = parse(parser, argv)

    def body() -> int:
        out = Path(args.out)
        if out.exists() and not args.force:
            shipped = out.resolve().parent == DEFAULT_POLICY_DIR
            raise ValueError(
                f"{out} exists{' (a shipped policy)' if shipped else ''}; "
                "pass --force to overwrite it"
            )
        if args.untrained:
            from policies.runtime import export_untrained_policy
            from sim_world.obs_layout import observation_layout_of

            world = config_from_dict(WarehouseConfig, world_overrides(args))
            layout = observation_layout_of(world)
            path = export_untrained_policy(out, world, args.seed, args.method, args.memory)
            size = f"K={layout.num_candidates}"
            print(
                f"{path}: untrained {args.method}, {layout.version}, layout {world.layout}, {size}"
            )
            return 0
        if args.scenario or args.layout or args.steps:
            parser.error("--scenario / --layout / --steps apply to --untrained only")
        from policies.checkpoint import export_run, resume_state

        ckpt = Path(args.ckpt)
        if not ckpt.is_file():
            raise FileNotFoundError(f"{ckpt}: no training checkpoint there")
        state = resume_state(ckpt, 0, False, "", continuing=False)
        if state.spec.kind != "warehouse":
            raise ValueError(
                f"{ckpt} is a {state.cfg.env} run; only warehouse policies are exported"
            )
        if args.command:
            state.command = args.command
        path = export_run(state, out)
        policy = load_policy(path, state.spec.layout)
        meta = policy.metadata
        memory = meta["memory"]
        if memory != "none":
            memory += f" over {meta['memory_steps']}"
        print(
            f"{path}: {path.stat().st_size / 1024:.0f} KiB, {meta['method']} ({meta['wire']} "
            f"wire, memory {memory}), iteration {state.iteration}, layout "
            f"{policy.layout.version}"
        )
        return 0

    return _run(body)


@returns_code
def figure_main(argv: Sequence[str] | None = None, prog: str = "scalecomm figure") -> int:
    """The grid benchmarks' figure (learning curves, mean and 95 % CI over seeds) and table."""
    from policies.benchmarks import FIGURE_ENVS
    from policies.figure import load_runs, plot, table

    parser = OneLineParser(prog=prog, description=figure_main.__doc__)
    parser.add_argument("--runs", default="runs/marl", help="root of the run directories")
    parser.add_argument("--out", default="runs/marl/benchmarks.png", help="PNG to write")
    parser.add_argument("--table", help="also write the markdown table to this file")
    parser.add_argument("--envs", nargs="+", default=list(FIGURE_ENVS), metavar="ENV",
                        help="panels (default: the figure's)")  # fmt: skip
    parser.add_argument("--methods", nargs="+", metavar="METHOD",
                        help="run folders to draw (default: the figure's six methods' folders, "
                        "M, M-gru or M-lstm)")  # fmt: skip
    parser.add_argument(
        "--message-worth", action="store_true",
        help="also evaluate each run's final policy with every peer masked: what its messages "
        "are worth (cached in the run's final_eval.json)",
    )  # fmt: skip
    args = parse(parser, argv)

    def body() -> int:
        runs = load_runs(args.runs, args.envs, args.methods)
        if not runs:
            raise ValueError(f"no runs under {args.runs} (expected ENV/METHOD/seedK/progress.csv)")
        path = plot(runs, args.out, args.envs)
        text = table(runs, args.envs, worth=args.message_worth)
        if args.table:
            Path(args.table).parent.mkdir(parents=True, exist_ok=True)
            Path(args.table).write_text(text)
        print(text, end="")
        print(f"figure -> {path}")
        return 0

    return _run(body)


@returns_code
def anchors_main(argv: Sequence[str] | None = None, prog: str = "scalecomm anchors") -> int:
    """The published numbers the grid benchmarks can be set against, beside our runs at the
    sources' budget ("published | ours"), and a plot of them."""
    from policies.anchors import plot, reproductions, table

    parser = OneLineParser(prog=prog, description=anchors_main.__doc__)
    parser.add_argument("--runs", nargs="+", default=["runs/marl20"], metavar="ROOT",
                        help="roots of run directories (ENV/METHOD/seedK), searched together; a "
                        "run counts for an anchor when its config.yaml has the anchor's "
                        "settings")  # fmt: skip
    parser.add_argument("--out", help="also write the markdown table to this file")
    parser.add_argument("--plot", help="PNG of the anchors that have a published number")
    parser.add_argument("--episodes", type=count(), help="score each finished seed's final "
                        "policy on this many held-out episodes, and the rule on the same ones "
                        "(default: the mean of its last evaluations, each on the run's own "
                        "eval_episodes); cached in the run's final_eval.json")  # fmt: skip
    args = parse(parser, argv)

    def body() -> int:
        missing = [root for root in args.runs if not Path(root).is_dir()]
        if missing:
            raise ValueError(f"no run directory {missing[0]}")
        found = reproductions(args.runs, episodes=args.episodes)
        text = table(found)
        if args.out:
            Path(args.out).write_text(text)
        print(text, end="")
        if args.plot:
            print(f"plot -> {plot(found, args.plot)}")
        return 0

    return _run(body)


@returns_code
def ship_main(argv: Sequence[str] | None = None, prog: str = "scalecomm ship") -> int:
    """Test the throughput table's best learned policy against the shipped one on fresh worlds,
    and with --write ship it if it is better (policies/ship.py)."""
    from policies.ship import TEST_SEED, ship

    parser = OneLineParser(prog=prog, description=ship_main.__doc__)
    parser.add_argument("--runs", required=True, help="the table's runs (with table.json)")
    parser.add_argument(
        "--policies", nargs="+", default=[], metavar="ROOT",
        help="run roots holding the runs' policy.pt (default: --runs; a table of records, "
        "results/tables_*, has none: name the runs root that trained them)",
    )  # fmt: skip
    add_world_arguments(parser, steps=300)
    parser.add_argument("--shipped", help="the file to test against (default: the shipped one "
                        "whose layout is the world's)")  # fmt: skip
    parser.add_argument("--episodes", type=count(2), default=20, help="fresh test worlds")
    parser.add_argument("--seed", type=int, default=TEST_SEED, help="first test world seed")
    parser.add_argument("--write", action="store_true",
                        help="replace the shipped file when the candidate is better")  # fmt: skip
    args = parse(parser, argv)

    def body() -> int:
        world = world_config(args.scenario, args.layout, args.steps)
        shipped = Path(args.shipped) if args.shipped else None
        verdict = ship(
            Path(args.runs), world, shipped, args.episodes, args.seed, args.write,
            [Path(root) for root in args.policies],
        )  # fmt: skip
        print(verdict.line())
        return 0

    return _run(body)


@returns_code
def archive_main(argv: Sequence[str] | None = None, prog: str = "scalecomm archive") -> int:
    """Record every finished run under --runs in --to, small enough for git: its config, its
    evaluation rows, its final policy's scores and its CPU time, without the checkpoint
    (policies/run_archive.py). `figure` and `anchors` read the records as they read runs."""
    from policies.run_archive import archive

    parser = OneLineParser(prog=prog, description=archive_main.__doc__)
    parser.add_argument("--runs", required=True, help="root of the run directories")
    parser.add_argument("--to", required=True, help="root of the records (e.g. results/NAME)")
    parser.add_argument("--episodes", type=count(), nargs="+", default=[], metavar="N",
                        help="also score each final policy on N held-out episodes (as "
                        "`anchors --episodes N` will ask)")  # fmt: skip
    args = parse(parser, argv)

    def body() -> int:
        done = archive(args.runs, args.to, args.episodes)
        if not done:
            raise ValueError(f"no runs under {args.runs} (expected folders with progress.csv)")
        for item in done:
            where = f" -> {item.record}" if item.record else ""
            print(f"{item.run}: {item.why}{where}")
        return 0

    return _run(body)


COMMANDS: dict[str, Callable[..., int]] = {
    "train": train_main,
    "ssl": ssl_main,
    "eval-repr": eval_repr_main,
    "eval": eval_main,
    "export": export_main,
    "figure": figure_main,
    "anchors": anchors_main,
    "ship": ship_main,
    "archive": archive_main,
}


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m policies VERB ...``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        print(f"usage: python -m policies {{{','.join(COMMANDS)}}} ...", file=sys.stderr)
        return 2
    return COMMANDS[argv[0]](argv[1:], prog=f"python -m policies {argv[0]}")
