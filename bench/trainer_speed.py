"""Seconds per training iteration of the one trainer, split into sim / inference / update, on
any env and method, feed-forward against recurrent, and against the two former trainers.

    python bench/trainer_speed.py --env warehouse [--iterations 3] [--recurrent]
    python bench/trainer_speed.py --env tj-easy --old-tree /work/old-trainer

Runs :func:`policies.trainer.train` for ``--iterations`` iterations (method ``--method``, Phase
I off: ``init=scratch``, so that only PPO is timed) and reports the mean of each iteration's
split:

* sim: the batched env's ``step`` (warehouse: pymunk physics, controller, tasks, LiDAR);
* inference: the policy's forward for every agent at every step (+ sampling);
* update: semi-MDP GAE + the PPO epochs (with the peers' recomputed messages and the
  auxiliary loss).

``--recurrent`` also times the same run with a GRU and prints the ratio. ``--old-tree PATH``
(a checkout of the revision before the one-trainer merge, e.g. ``git worktree add PATH
13fe262``) times the former trainer of the env (``scalecomm ppo`` for the warehouse,
``scalecomm marl train`` for a grid) at the same settings, alternating new and old
``--pairs`` times in one run (the machine's load changes; pairs make the ratio honest), and
prints new / old seconds per env step. ``--against PATH`` (a checkout of the one trainer at
another revision, e.g. ``git worktree add PATH HEAD`` before a change) pairs this tree's
trainer with that one's the same way, at the same settings (``--memory``, ``--layout``,
``--set``), each tree first in every other pair, and prints this / that CPU per env step:

    python bench/trainer_speed.py --env warehouse --method cacl --memory gru --layout medium \
        --iterations 2 --against /tmp/wt-before --pairs 2

The pairs compare the CPU time of the process (one torch thread each, the first iteration,
which loads and warms up, left out): on a shared machine wall time swings with the load, CPU
time much less.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(os.environ.get("TRAINER_SPEED_TREE") or Path(__file__).resolve().parents[1])
"""The tree whose trainer is timed: this one, or ``--against``'s in a child process."""
sys.path.insert(0, str(ROOT))
KEYS = ("time/sim_s", "time/inference_s", "time/update_s", "time/iteration_s")


def new_run(
    env: str,
    method: str,
    iterations: int,
    memory: str = "none",
    layout: str | None = None,
    sets: Sequence[str] = (),
) -> dict:
    """Mean split of ``iterations`` iterations of the one trainer (this process); ``layout``
    a warehouse preset, ``sets`` key=value config overrides."""
    from policies.train_config import make_config
    from policies.trainer import train

    base = None
    if layout:
        from sim_world.config import world_config
        from sim_world.config_io import config_to_dict

        base = {"world": config_to_dict(world_config("decentralised", layout, None))}

    def config(n: int):
        return make_config(env, method, base=base, overrides=[
            f"iterations={n}", "init=scratch", "progress=false", "tensorboard=false",
            "eval_episodes=0", f"policy.memory={memory}", *sets,
        ])  # fmt: skip

    train(config(1))  # warm-up: imports, first allocations
    cfg = config(iterations)
    cpu = time.process_time()
    hist = train(cfg).history
    means = {k: float(np.mean([r[k] for r in hist])) for k in KEYS}
    means["cpu_s"] = (time.process_time() - cpu) / iterations
    means["env_steps"] = cfg.rollout_steps * cfg.num_envs
    return means


OLD_SCRIPT = """
import json, sys, time
import numpy as np
env, method, iterations = sys.argv[1], sys.argv[2], int(sys.argv[3])
def run(n):
    if env == "warehouse":
        from policies.ppo import train
        from policies.ppo_config import PPOConfig
        cfg = PPOConfig(iterations=n, progress=False)
        cfg.model.comm = "off" if method == "none" else "continuous"
        return cfg, train(cfg).history, cfg.rollout_steps * cfg.num_worlds
    from policies.marl.ppo import MarlPPOConfig, train
    cfg = MarlPPOConfig(env=env, method=method, iterations=n, progress=False,
                        eval_every=10**9, eval_episodes=1)
    return cfg, train(cfg)[1], cfg.rollout_steps * cfg.num_envs
run(1)
cpu = time.process_time()
cfg, hist, steps = run(iterations)
means = {"time/iteration_s": float(np.mean([r["time/iteration_s"] for r in hist]))}
means["cpu_s"] = (time.process_time() - cpu) / iterations
means["env_steps"] = steps
print(json.dumps(means))
"""


def old_run(tree: Path, env: str, method: str, iterations: int) -> dict:
    """The former trainer of ``env``, run from ``tree`` in a child process (its own modules)."""
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(OLD_SCRIPT)
    run = subprocess.run(
        [sys.executable, f.name, env, method, str(iterations)], cwd=tree, check=True,
        capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(tree)},
    )  # fmt: skip
    return json.loads(run.stdout.strip().splitlines()[-1])


def new_run_child(settings: dict, tree: Path | None = None) -> dict:
    """:func:`new_run` (``settings``: its keyword arguments) in a fresh child process of
    ``tree``'s trainer (default this one's), as the former trainer's runs are: run after run in
    one process, the one trainer's CPU per step crept up by up to 40 % (allocator and caches),
    which made the pairs compare a worn process with fresh ones."""
    run = subprocess.run(
        [sys.executable, __file__, "--child", json.dumps(settings)], cwd=tree or ROOT,
        check=True, capture_output=True, text=True,
        env={**os.environ, "TRAINER_SPEED_TREE": str(tree or ROOT)},
    )  # fmt: skip
    return json.loads(run.stdout.strip().splitlines()[-1])


def per_step(means: dict) -> float:
    """CPU seconds per env step."""
    return means["cpu_s"] / means["env_steps"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="warehouse")
    parser.add_argument("--method", default="scalecomm")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--recurrent", action="store_true", help="also time a GRU policy")
    parser.add_argument("--old-tree", type=Path, help="checkout of the pre-merge revision")
    parser.add_argument("--pairs", type=int, default=2, help="new/old pairs with --old-tree")
    parser.add_argument(
        "--old-method",
        help="the former trainer's method to pair with (default --method; e.g. cacl against "
        "the new cacl-shared: the former CACL was one shared network)",
    )
    parser.add_argument("--memory", default="none", help="the timed policy's memory")
    parser.add_argument("--layout", help="warehouse layout preset (default: the config's)")
    parser.add_argument("--set", action="append", default=[], help="key=value config field")
    parser.add_argument("--against", type=Path, help="checkout of the one trainer to pair with")
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--child", help=argparse.SUPPRESS)  # a JSON of new_run's arguments
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(new_run(**json.loads(args.child))))
        return 0
    settings = {"env": args.env, "method": args.method, "iterations": args.iterations,
                "memory": args.memory, "layout": args.layout, "sets": args.set}  # fmt: skip
    if args.against:
        out = {"env": args.env, "method": args.method, "memory": args.memory,
               "layout": args.layout, "sets": args.set, "against": str(args.against),
               "load": os.getloadavg()[0]}  # fmt: skip
        ratios = []
        for pair in range(args.pairs):
            # Every other pair runs the other tree first: on this machine the first child of
            # a pair ran about 11 % slower than the second, tree against the same tree.
            first_here = pair % 2 == 0
            trees = (None, args.against) if first_here else (args.against, None)
            times = [new_run_child(settings, tree) for tree in trees]
            a, b = times if first_here else times[::-1]
            ratios.append(per_step(a) / per_step(b))
            print(f"  pair: this tree {a['cpu_s']:.2f} CPU-s / iteration (update "
                  f"{a['time/update_s']:.2f} s), {args.against} {b['cpu_s']:.2f} (update "
                  f"{b['time/update_s']:.2f} s): ratio {ratios[-1]:.3f}", flush=True)  # fmt: skip
        out["ratios"] = ratios
        print(f"  this / {args.against} CPU per env step: median {np.median(ratios):.3f} over "
              f"{len(ratios)} pairs")  # fmt: skip
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=1))
        return 0
    out: dict = {"env": args.env, "method": args.method, "old_method": args.old_method,
                 "load": os.getloadavg()[0]}  # fmt: skip
    new = new_run(**settings)
    out["new"] = new
    print(f"{args.env} {args.method}: {new['env_steps']} env steps per iteration, mean of "
          f"{args.iterations} iterations")  # fmt: skip
    for k in KEYS[:3]:
        share = 100 * new[k] / new["time/iteration_s"]
        print(f"  {k[5:-2]:>10}: {new[k]:6.2f} s  ({share:4.1f} %)")
    print(f"  {'total':>10}: {new['time/iteration_s']:6.2f} s/iteration "
          f"({new['env_steps'] / new['time/iteration_s']:.0f} env steps/s)")  # fmt: skip
    if args.recurrent:
        gru = new_run(**{**settings, "memory": "gru"})
        out["gru"] = gru
        print(f"  GRU: {gru['time/iteration_s']:.2f} s/iteration = "
              f"{gru['time/iteration_s'] / new['time/iteration_s']:.2f} x feed-forward "
              f"(update {gru['time/update_s']:.2f} s vs {new['time/update_s']:.2f} s)")  # fmt: skip
    if args.old_tree:
        ratios = []
        for _ in range(args.pairs):
            a = new_run_child(settings)
            b = old_run(args.old_tree, args.env, args.old_method or args.method, args.iterations)
            ratios.append(per_step(a) / per_step(b))
            print(f"  pair: new {per_step(a) * 1e3:.3f} ms CPU / env step, old "
                  f"{per_step(b) * 1e3:.3f} ms: ratio {ratios[-1]:.3f}", flush=True)  # fmt: skip
        out["ratios"] = ratios
        print(
            f"  new / old CPU per env step: median {np.median(ratios):.3f} over {len(ratios)} "
            "pairs (goal <= 1.05)"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
