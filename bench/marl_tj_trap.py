"""Why Traffic-Junction stays at the all-gas policy: PPO given the whole state does too.

    python bench/marl_tj_trap.py [--iterations 200] [--ent 0.01 0.1 0.15 0.2 0.3]

Diagnosis, not a benchmark: tj-easy where every car also observes every car's on-road flag, last
action, route and position (what perfect communication could deliver), trained with the figure's
trainer and method ``none`` for each entropy coefficient. Prints the evaluation success rate (%)
every 20 learning steps and the policy entropy. If privileged PPO cannot leave the all-gas policy
(about 16-23 % success) within the figure's budget, no communication method can be expected to.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sim_world.marl as marl  # noqa: E402
from policies.train_config import make_config  # noqa: E402
from policies.trainer import train  # noqa: E402
from sim_world.marl.traffic_junction import BatchedTrafficJunction  # noqa: E402

OWN = 6
"""On tj-easy the first 6 features of a car are on-road, last action, route (2), row, column."""


class WholeStateTrafficJunction(BatchedTrafficJunction):
    """tj-easy whose observation appends the first OWN features of every car."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.own_dim = self.obs_dim
        self.obs_dim = self.own_dim + OWN * self.num_agents

    def observe(self) -> np.ndarray:
        full, self.obs_dim = self.obs_dim, self.own_dim
        own = super().observe()
        self.obs_dim = full
        E, N = own.shape[:2]
        everyone = np.repeat(own[..., :OWN].reshape(E, 1, N * OWN), N, axis=1)
        return np.concatenate([own, everyone], axis=-1)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--ent", type=float, nargs="+", default=[0.01, 0.1, 0.15, 0.2, 0.3])
    args = parser.parse_args(argv)
    b = marl.BENCHMARKS["tj-easy"]
    marl.BENCHMARKS["tj-easy"] = dataclasses.replace(b, core=WholeStateTrafficJunction)
    print("| entropy coef | eval success % every 20 learning steps | entropy at 20, 40, ... |")
    print("|---|---|---|")
    for ent in args.ent:
        sets = [f"iterations={args.iterations}", f"ent_coef={ent}", "eval_every=20"]
        cfg = make_config("tj-easy", "none", overrides=[*sets, "progress=false"])
        history = train(cfg).history
        success = [f"{100 * r['eval/success']:.0f}" for r in history if "eval/success" in r]
        entropy = [f"{r['losses/entropy']:.2f}" for r in history[19::20]]
        print(f"| {ent} | {' '.join(success)} | {' '.join(entropy)} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
