"""A recurrent update's replay alone: CPU ms for its forward and backward against torch's own.

    python bench/memory_replay.py [--steps 16 --rows 256 --inputs 64 --hidden 128 --rounds 30]

The shape is a Predator-Prey (GRU) minibatch's: L = 16 steps of R = 256 rows (64 chunks x 4
predators). Times, one torch thread, rounds alternating so the load hits each alike:

* ``replay``: :func:`policies.memory.replay` (with resets where trajectories start);
* ``nn.GRU``: torch's fused sequence GRU over the same inputs (no resets: its lower bound);
* ``GRUCell loop``: ``nn.GRUCell`` stepped L times.

Each is its forward and the backward of the mean square of every step's output.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sim_world.arguments import count  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=count(), default=16)
    parser.add_argument("--rows", type=count(), default=256)
    parser.add_argument("--inputs", type=count(), default=64)
    parser.add_argument("--hidden", type=count(), default=128)
    parser.add_argument("--rounds", type=count(), default=30)
    args = parser.parse_args(argv)

    import torch

    from policies.memory import GRUMemory, replay

    torch.set_num_threads(1)
    torch.manual_seed(0)
    L, R, D, H = args.steps, args.rows, args.inputs, args.hidden
    core = GRUMemory(D, H)
    x = torch.randn(1, L, R, D, requires_grad=True)
    state, start = torch.zeros(1, R, H), torch.rand(L, 1, R) < 0.05
    gru = torch.nn.GRU(D, H)
    xs = x[0].detach().clone().requires_grad_()

    def ours():
        torch.stack(replay([core], x, state, start)).square().mean().backward()

    def fused():
        gru(xs)[0].square().mean().backward()

    def cells():
        h, out = torch.zeros(R, H), []
        for p in range(L):
            h = core.cell(xs[p], h)
            out.append(h)
        torch.stack(out).square().mean().backward()

    runs = {"replay": ours, "nn.GRU": fused, "GRUCell loop": cells}
    for fn in runs.values():
        fn()  # warm-up
    totals = dict.fromkeys(runs, 0.0)
    for k in range(args.rounds):
        names = list(runs) if k % 2 == 0 else list(reversed(runs))
        for name in names:
            tic = time.process_time()
            runs[name]()
            totals[name] += time.process_time() - tic
    print(f"| (1, {L}, {R}, {D}) -> {H}, forward + backward | CPU ms |\n|---|---|")
    for name, total in totals.items():
        print(f"| {name} | {total / args.rounds * 1000:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
