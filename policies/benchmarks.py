"""The benchmark figure's run matrix: which levels, methods, seeds and budgets.

Budgets are fixed per benchmark before any run and are the same for every method (the issue:
same budget, seeds, network size and hyper-parameters for every method; nothing is tuned on the
evaluation seeds). A budget is a number of env steps (:data:`BUDGET_ENV_STEPS`: the sources'),
in learning steps of 4,096 env steps (PPO iterations of 64 copies x 64 steps).
Every run trains with :mod:`policies.trainer` (``scalecomm train --env E --method M --seed S``);
``--recurrent gru`` runs write beside them under ``<method>-gru``.

Which Predator-Prey: the figure uses ma-gym's PredatorPrey7x7 rules (``pp-7x7``), because the
paper's Predator-Prey reward (about 35, higher is better) is on that scale (team reward summed
over 4 predators, at most 40) and cannot be on IC3Net's (episode rewards <= 0). IC3Net's levels
are available as ``pp-easy`` / ``pp-medium`` / ``pp-hard``.
"""

from __future__ import annotations

from pathlib import Path

from policies.methods import FIGURE_METHODS

FIGURE_ENVS = ("tj-easy", "pp-7x7", "find-goal")
"""One panel each, in this order."""
SEEDS = (0, 1, 2, 3, 4)
ENV_STEPS_PER_ITERATION = 4_096
"""A learning step of the grids: 64 copies x 64 steps (policies.train_config.GRID_DEFAULTS)."""
BUDGET_ENV_STEPS = {"tj-easy": 6_144_000, "pp-7x7": 6_144_000, "find-goal": 6_144_000}
"""Env steps per run: AEComm's Find-Goal budget (300,000 A3C updates of up to 20 steps, about
6 M) rounded up to whole learning steps, for every panel. Traffic-Junction gets the same order:
IC3Net's 160 M (2,000 epochs x 10 updates x 8,000 steps) are 26 times that; 6 M cost a recurrent
`dial` run here 1,650 CPU-s (results/figure)."""
ITERATIONS = {env: -(-steps // ENV_STEPS_PER_ITERATION) for env, steps in BUDGET_ENV_STEPS.items()}
"""Learning steps per run (1,500 each)."""
LONG_ITERATIONS = {"tj-easy": 4 * ITERATIONS["tj-easy"]}
"""The longer budget a Traffic-Junction anchor is also run at (6,000 learning steps, 24.6 M env
steps, about 2 CPU hours a recurrent `dial` run here): the issue lets a communicating method
train that long to leave all-gas, and at the figure's budget `dial`'s success was still flat at
about 51 % with the learning rate annealed to 0 (docs/marl.md). Its own anchor row, never mixed
into the figure's."""
EVAL_EVERY = {"tj-easy": 25, "pp-7x7": 50, "find-goal": 50}
"""Learning steps between evaluations (each of 1,000 held-out episodes)."""
FINAL_EVALS = 3
"""A run's final score = mean of its last this many evaluations."""
MEMORY = "gru"
"""The figure's policies are recurrent, as every source's (IC3Net LSTM 128, AEComm LSTM 256,
CACL GRU)."""
PROTOCOL = {"tj-easy": ("add_rate_start=0.1", "curriculum=[0.125,0.625]")}
"""Training settings of a benchmark besides its budget: Traffic-Junction with IC3Net's
arrival-rate curriculum, 0.1 -> the level's 0.3 over epochs 250-1,250 of its 2,000 (the same
fractions of our run); evaluation is always at the level's rate."""

PAPER = {
    "tj-easy": {"scalecomm": "> 99 % success in < 100 learning steps"},
    "pp-7x7": {"scalecomm": "~ 35"},
    "find-goal": {
        "scalecomm": "~ 120",
        "cacl": "~ 175",
        "cacl-dial": "~ 140",
        "aecomm": "~ 215",
        "aecomm-dial": "~ 200",
    },
}
"""What the SCALE-COMM paper reports (text of its "Benchmark results"; no baseline numbers are
given for Traffic-Junction and Predator-Prey)."""

LABELS = {
    "none": "no communication",
    "scalecomm": "SCALE-COMM",
    "aecomm": "AEComm",
    "aecomm-dial": "AEComm-DIAL",
    "cacl": "CACL",
    "cacl-dial": "CACL-DIAL",
    "dial": "DIAL (differentiable channel, CommNet-style)",
}


def label(method: str) -> str:
    """A run folder's method as the figure names it (``aecomm-gru`` -> ``AEComm (GRU)``)."""
    for memory in ("gru", "lstm"):
        if method.endswith(f"-{memory}"):
            base = method[: -len(memory) - 1]
            return f"{LABELS.get(base, base)} ({memory.upper()})"
    return LABELS.get(method, method)


def run_dir(root: str | Path, env: str, method: str, seed: int) -> Path:
    """Where one run of the matrix writes (``root/env/method/seed<k>``)."""
    return Path(root) / env / method / f"seed{seed}"


def matrix(envs=FIGURE_ENVS, methods=FIGURE_METHODS, seeds=SEEDS) -> list[tuple[str, str, int]]:
    """Every (env, method, seed) of the figure, seeds outermost so partial runs stay balanced."""
    return [(e, m, s) for s in seeds for e in envs for m in methods]
