"""CPU seconds of a held-out evaluation, stepping only the copies still running against every
copy (the former loop), paired in one process.

    python bench/eval_speed.py --ckpt runs/marl20_grid/find-goal/none-gru/seed0/checkpoint.pt
    python bench/eval_speed.py --env find-goal --method none --train 40   # a briefly trained one

With ``--ckpt`` the run's final policy; else ``--train`` learning steps of a fresh GRU run
(an untrained Find-Goal policy times out in every copy, at 512 steps, so there is nothing to
skip). Plays ``--episodes`` held-out episodes (greedy or sampled as the run evaluates)
``--pairs`` times each way, alternating, and prints both CPU times, their ratio and the mean
episode length (the skipped share grows with the spread between a batch's shortest and longest
episodes). Both ways give the same statistics (tests/policies/test_evaluate.py).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sim_world.arguments import count  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", help="a run's checkpoint.pt")
    parser.add_argument("--env", default="find-goal")
    parser.add_argument("--method", default="none")
    parser.add_argument("--train", type=count(), default=40, help="learning steps without --ckpt")
    parser.add_argument("--episodes", type=count(), default=1000)
    parser.add_argument("--pairs", type=count(), default=2)
    args = parser.parse_args(argv)

    import numpy as np
    import torch

    import policies.evaluate as evaluate
    from policies.checkpoint import config_of, load_trained
    from policies.cli import train_main

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as out:
        ckpt = args.ckpt
        if ckpt is None:
            train_main(["--env", args.env, "--method", args.method, "--recurrent", "--out", out,
                        "--no-progress", "--iterations", str(args.train), "--set",
                        "eval_episodes=0", "--set", "tensorboard=false"])  # fmt: skip
            ckpt = str(Path(out) / "checkpoint.pt")
        policy, state = load_trained(ckpt)
    cfg = config_of(state)
    spec = cfg.spec()
    running_only = evaluate._step_running

    def every_copy(policy, running, obs, prev_sent, heard, sent_state, start):
        return policy.step(torch.from_numpy(obs), prev_sent, torch.from_numpy(heard),
                           sent_state, torch.from_numpy(start))  # fmt: skip

    cpu = {"running copies": 0.0, "every copy": 0.0}
    lengths = []
    for k in range(2 * args.pairs):
        name = list(cpu)[(k + k // 2) % 2]  # ABBA: each way first in every other pair
        evaluate._step_running = running_only if name == "running copies" else every_copy
        tic = time.process_time()
        stats = evaluate.run_episodes(policy, spec, args.episodes, greedy=cfg.eval_greedy)
        cpu[name] += time.process_time() - tic
        lengths = [s["length"] for s in stats]
    evaluate._step_running = running_only
    a, b = (cpu[n] / args.pairs for n in cpu)
    print(f"{spec.name}, {args.episodes} episodes (mean length {np.mean(lengths):.1f}, longest "
          f"{max(lengths):.0f}): running copies {a:.2f} CPU-s, every copy {b:.2f} CPU-s, "
          f"ratio {a / b:.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
