"""Where a learning step of the one trainer goes: the functions and torch ops by their own CPU.

    python bench/trainer_profile.py --env pp-7x7 --method none --recurrent [--iterations 6]
    python bench/trainer_profile.py --env warehouse --method scalecomm --init scratch \
        --scenario decentralised --layout medium --iterations 3

Flags this script does not know go to ``scalecomm train`` as they are (``--init``, ``--layout``,
``--set KEY=VALUE``...).

Trains ``--iterations`` learning steps (one torch thread, no evaluations, nothing kept) under
``cProfile`` and prints the ``--top`` entries by their own time. A torch op is one entry
(``torch.baddbmm``), the whole autograd backward is ``run_backward``, and tensor arithmetic
written as operators is counted in the Python function that does it. The first iteration's
imports and allocations are included: use a few iterations. ``bench/trainer_speed.py`` gives
the sim / inference / update split and paired comparisons between two trees.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import pstats  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sim_world.arguments import count  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="pp-7x7")
    parser.add_argument("--method", default="none")
    parser.add_argument("--recurrent", action="store_true", help="a GRU policy")
    parser.add_argument("--iterations", type=count(), default=6, help="learning steps")
    parser.add_argument("--top", type=count(), default=25, help="entries printed")
    args, train_flags = parser.parse_known_args(argv)

    import torch

    from policies.cli import train_main

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as out:
        argv = ["--env", args.env, "--method", args.method, "--out", out, "--no-progress",
                "--iterations", str(args.iterations), "--set", "eval_episodes=0",
                "--set", "tensorboard=false"]  # fmt: skip
        argv += ["--recurrent"] if args.recurrent else []
        argv += train_flags
        profile = cProfile.Profile()
        profile.enable()
        code = train_main(argv)
        profile.disable()
    if code:
        return code
    pstats.Stats(profile).sort_stats("tottime").print_stats(args.top)
    return 0


if __name__ == "__main__":
    sys.exit(main())
