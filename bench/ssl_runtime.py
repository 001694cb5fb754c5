"""Seconds per SSL epoch of every method, interleaved so that machine load hits all alike.

    .venv/bin/python bench/ssl_runtime.py                       # paper data, 1 thread
    .venv/bin/python bench/ssl_runtime.py --threads 2 --rounds 10

The methods' training steps (augmentation, pair indices, forward, backward, optimiser, EMA /
queue / prototype bookkeeping: everything :func:`policies.ssl.train` does per step) run in
round-robin blocks of ``--steps`` steps, ``--rounds`` times; the per-step time of a method is the
median (and min) over its blocks, times ``steps_per_epoch`` for seconds per epoch. The
representation table (bench/ssl_table.py) reports the same figure from whole training runs.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from policies.augment import Augmenter  # noqa: E402
from policies.config import load_config  # noqa: E402
from policies.data import FrameSampler, UniformSampler, load_split  # noqa: E402
from policies.ssl import SSLConfig  # noqa: E402
from policies.ssl_methods import METHODS, Batch, batch_pairs, build_method  # noqa: E402


def stepper(name: str, cfg: SSLConfig, buffer, flat: torch.Tensor) -> Callable[[int], None]:
    """A function that runs ``n`` training steps of method ``name``."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    gen = torch.Generator().manual_seed(0)
    method = build_method(name, buffer.layout, cfg.encoder, cfg.loss)
    opt = torch.optim.Adam([p for p in method.parameters() if p.requires_grad], lr=cfg.lr)
    aug = Augmenter(buffer.layout)
    if method.frame_offsets is not None:
        sampler = FrameSampler(buffer, cfg.batch_size, method.frame_offsets, rng)
    else:
        sampler = UniformSampler(len(buffer), cfg.batch_size, rng)
    ids = [buffer[k] for k in ("episode", "step", "agent")]

    def run(n: int) -> None:
        for rows in sampler.epoch(n):
            x = flat[rows]
            batch = Batch(aug(x, cfg.augment.view_a, gen), aug(x, cfg.augment.view_b, gen))
            if method.frame_offsets is not None:
                pairs = batch_pairs(*(a[rows] for a in ids), cfg.loss.cpc_k)
                batch.cross, batch.cpc, batch.ts = pairs["cross"], pairs["cpc"], pairs["ts"]
            loss, _ = method.loss(batch, progress=0.5)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            method.after_step()

    return run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", help="SSLConfig YAML")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--steps", type=int, default=10, help="steps per block")
    parser.add_argument("--methods", nargs="+", default=sorted(METHODS), choices=sorted(METHODS))
    parser.add_argument("--cache", default="runs/ssl_table/data", help="sim buffer cache")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = load_config(SSLConfig, args.config, [f"data.cache_dir={args.cache}", *args.set])
    buffer = load_split(cfg.data, "train")
    flat = torch.from_numpy(buffer.flat_observations())
    steps_per_epoch = cfg.steps_per_epoch or len(buffer) // cfg.batch_size
    runners = {name: stepper(name, cfg, buffer, flat) for name in args.methods}
    for run in runners.values():  # warm-up
        run(2)
    wall = {name: [] for name in runners}
    cpu = {name: [] for name in runners}
    for _ in range(args.rounds):
        for name, run in runners.items():
            w, c = time.perf_counter(), time.process_time()
            run(args.steps)
            wall[name].append((time.perf_counter() - w) / args.steps)
            cpu[name].append((time.process_time() - c) / args.steps)
    print(f"{len(buffer)} rows, batch {cfg.batch_size}, {steps_per_epoch} steps/epoch, "
          f"{args.threads} thread(s), {args.rounds} rounds x {args.steps} steps")  # fmt: skip
    print("| method | s/epoch (median wall) | min wall | median CPU |")
    print("|---|---|---|---|")
    for name in runners:
        w, c = np.array(wall[name]) * steps_per_epoch, np.array(cpu[name]) * steps_per_epoch
        print(f"| {name} | {np.median(w):.2f} | {w.min():.2f} | {np.median(c):.2f} |")
    if "scalecomm" in runners and "simclr" in runners:
        for label, table in (("median wall", wall), ("min wall", wall), ("median CPU", cpu)):
            pick = np.min if label.startswith("min") else np.median
            ratio = pick(table["scalecomm"]) / pick(table["simclr"])
            print(f"SCALE-COMM / SimCLR ({label}): {ratio:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
