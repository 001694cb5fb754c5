"""The throughput table: reference policies and trained policies on held-out worlds.

    scalecomm eval --runs runs/ppo_table --out runs/ppo_table/table
    scalecomm eval --policy policies/default_policy/scalecomm_small.pt

Paper, "Throughput and Efficiency Analysis": ``small`` preset (3 agents), 300-step episodes,
deliveries per episode (mean +- sd) and unassigned time (% of agent steps idle while open tasks
waited). Every row is evaluated on the same held-out worlds (world seeds 10,000 + e, e < episodes;
training worlds start at 10,000,000, see :data:`policies.train_config.TRAIN_SEED_STRIDE`).
Learned policies act greedily (argmax of the logits) with the peers' previous-step messages, as
the agent node does (:func:`policies.evaluate.run_episodes`).

``--runs DIR`` expects ``DIR/<row>/seed<N>/checkpoint.pt`` (what ``bench/ppo_table.py`` trains);
rows: those of :data:`TABLE_ROWS` that have runs. The mean +- sd of a learned row is over all
seeds x episodes; "seed sd" is the sd of the per-seed means. Writes ``<out>.md``,
``<out>.json`` and ``<out>.png`` (bars + learning curves).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from policies.checkpoint import load_trained
from policies.data import world_fingerprint
from policies.envs import env_spec
from policies.evaluate import run_episodes as run_learned
from policies.learning_curves import CONVERGED_GAIN, last_quarter_fit, read_csv
from policies.run_record import revisions_note
from policies.runtime import PolicyRuntime
from sim_world import WarehouseConfig
from sim_world.evaluate import run_episodes
from sim_world.stats import mean_sd, paired_difference

EVAL_SEED = 10_000
REFERENCE_ROWS = (
    ("random", "random"),
    ("greedy", "greedy (nearest task)"),
    ("job", "own-observation rule (shortest whole job)"),
    ("auction", "decentralised auction (explicit bids)"),
    ("oracle", "centralised oracle (myopic)"),
    ("planner", "centralised planner (the ceiling)"),
)
TABLE_ROWS: dict[str, tuple[str, list[str]]] = {
    # row: (label, the scalecomm train flags that make its runs; "" none: evaluated, not trained)
    "none": ("no messages (method none)", ["--method", "none", "--init", "scratch"]),
    "nomsg": ("no messages, SCALE-COMM init", ["--method", "none", "--init", "scalecomm"]),
    "scratch": ("SCALE-COMM messages, no Phase I", ["--method", "scalecomm", "--init", "scratch"]),
    "simclr": ("SCALE-COMM messages, SimCLR init", ["--method", "scalecomm", "--init", "simclr"]),
    "moco": ("SCALE-COMM messages, MoCo init", ["--method", "scalecomm", "--init", "moco"]),
    "swav": ("SCALE-COMM messages, SwAV init", ["--method", "scalecomm", "--init", "swav"]),
    "scalecomm": ("SCALE-COMM (the paper's recipe)", ["--method", "scalecomm"]),
    "frozen": ("SCALE-COMM, encoder frozen (heads trained)",
               ["--method", "scalecomm", "--freeze-encoder"]),
    "frozen-simclr": ("SimCLR, encoder frozen (heads trained)",
                      ["--method", "scalecomm", "--init", "simclr", "--freeze-encoder"]),
    "frozen-moco": ("MoCo, encoder frozen (heads trained)",
                    ["--method", "scalecomm", "--init", "moco", "--freeze-encoder"]),
    "frozen-swav": ("SwAV, encoder frozen (heads trained)",
                    ["--method", "scalecomm", "--init", "swav", "--freeze-encoder"]),
    "token": ("SCALE-COMM, token wire", ["--method", "scalecomm", "--wire", "token"]),
    "dial": ("DIAL: SCALE-COMM init, receivers' gradient into the messages",
             ["--method", "dial", "--init", "scalecomm"]),
    "aecomm": ("AEComm", ["--method", "aecomm"]),
    "aecomm-dial": ("AEComm-DIAL", ["--method", "aecomm-dial"]),
    "cacl": ("CACL (decentralised)", ["--method", "cacl"]),
    "cacl-dial": ("CACL-DIAL", ["--method", "cacl-dial"]),
    "none-gru": ("no messages, GRU", ["--method", "none", "--init", "scratch", "--recurrent"]),
    "scalecomm-gru": ("SCALE-COMM, GRU", ["--method", "scalecomm", "--recurrent"]),
    "dial-gru": ("DIAL, GRU", ["--method", "dial", "--init", "scalecomm", "--recurrent"]),
    "aecomm-gru": ("AEComm, GRU", ["--method", "aecomm", "--recurrent"]),
    "cacl-gru": ("CACL, GRU", ["--method", "cacl", "--recurrent"]),
    "masked": ("SCALE-COMM, peers masked at test", []),
}  # fmt: skip
"""Every row of the table: one registry for the runner (``bench/ppo_table.py``), which trains
the rows with flags, and the table, which labels them."""
LEARNED_ROWS = tuple((key, label) for key, (label, _) in TABLE_ROWS.items())
EVAL_ONLY = {"masked": "scalecomm"}
"""Rows that evaluate another row's runs another way (``masked``: no robot hears a peer)."""
NO_MESSAGE_ROWS = ("random", "greedy", "job", "none", "nomsg", "masked", "none-gru")
"""Rows in which no robot uses a message: the best of them is what communication must beat."""


def same_memory_baseline(row: str) -> str | None:
    """The no-message row with ``row``'s memory (``none-gru`` for a recurrent row, ``none`` for
    a feed-forward one), or None for a row that sends no message or is not trained here.

    The best no-message row mixes two effects in a GRU row's gain, the memory's and the
    messages'; only against the policy with the same memory and no messages is the gain the
    messages' alone.
    """
    if row in NO_MESSAGE_ROWS or row not in TABLE_ROWS:
        return None
    return "none-gru" if "--recurrent" in TABLE_ROWS[row][1] else "none"


CEILING = "planner"
PAPER = {
    "simclr": (35.30, 2.57, 44.46),
    "moco": (35.10, 2.81, 43.58),
    "swav": (35.20, 2.04, 45.56),
    "scalecomm": (37.20, 1.80, 41.95),
}
"""Paper Table "throughput": deliveries mean, sd, unassigned % (their world, not ours)."""


def evaluate_policy_file(
    path: str | Path,
    config: WarehouseConfig,
    episodes: int = 20,
    seed: int = EVAL_SEED,
    sample: bool = False,
    token: bool | None = None,
    mask_peers: bool = False,
) -> list[dict]:
    """KPIs of an exported TorchScript policy (checked against the world's layout), run as the
    ROS agents run it.

    ``token``: a unit-vector policy exchanges only prototype ids (True); None or False keep
    the file's own wire. ``mask_peers``: no robot ever hears a peer.
    """
    spec = env_spec("warehouse", config)
    # TorchScript: the evaluation batches every world's robots through the module itself.
    runtime = PolicyRuntime.load(
        path, spec.layout, token=bool(token), one_thread=False, runtime="torchscript"
    )
    return run_learned(runtime, spec, episodes, seed, greedy=not sample, mask_peers=mask_peers)


def summarise_kpis(kpis: list[dict]) -> dict[str, tuple[float, float]]:
    """KPI -> (mean, sample sd) over episodes."""
    return {
        k: mean_sd([e[k] for e in kpis])
        for k in ("deliveries", "unassigned_pct", "idle_pct", "conflicts", "collisions")
    }


# --------------------------------------------------------------------------- the table


HELD_OUT_FILE = "held_out_kpis.json"
"""Cache of a finished run's per-world KPIs on the table's held-out worlds, in its folder:
{"iteration": its checkpoint's, "kpis": {settings key: [KPIs per world]}}. A table made again
evaluates nothing already evaluated, and a run's record (:mod:`policies.run_archive`, no
checkpoint) keeps its row on another machine."""


def held_out_kpis(
    run: Path, config: WarehouseConfig, episodes: int, seed: int, sample: bool, masked: bool
) -> tuple[list[dict] | None, int, str]:
    """(per-world KPIs or None, iteration, why None) of the finished run in ``run`` on the
    held-out worlds ``seed..seed + episodes - 1``: from its cache, else from its checkpoint
    (then cached). None for a run still training, or a record not evaluated on these worlds."""
    from policies.run_record import ARCHIVE_FILE

    key = f"{world_fingerprint(config)}/{episodes}/{seed}/{'sample' if sample else 'greedy'}"
    key += "/masked" if masked else ""
    ckpt_path, cache = run / "checkpoint.pt", run / HELD_OUT_FILE
    if ckpt_path.is_file():
        policy, state = load_trained(ckpt_path)
        iteration, planned = int(state["iteration"]), int(state["config"]["iterations"])
    else:
        import yaml

        iteration = int(json.loads((run / ARCHIVE_FILE).read_text())["iteration"])
        planned = int((yaml.safe_load((run / "config.yaml").read_text()) or {})["iterations"])
        policy = None
    if iteration < planned:
        return None, iteration, f"{iteration} of {planned} iterations"
    kept = json.loads(cache.read_text()) if cache.is_file() else {}
    if kept.get("iteration") != iteration:
        kept = {"iteration": iteration, "kpis": {}}
    if key not in kept["kpis"]:
        if policy is None:
            return None, iteration, "a record not evaluated on these held-out worlds"
        spec = env_spec("warehouse", config)
        kept["kpis"][key] = run_learned(
            policy, spec, episodes, seed, greedy=not sample, mask_peers=masked
        )
        cache.write_text(json.dumps(kept) + "\n")
    return kept["kpis"][key], iteration, ""


def evaluate_runs(
    runs: Path,
    config: WarehouseConfig,
    episodes: int,
    seed: int,
    sample: bool = False,
    rows=LEARNED_ROWS,
    progress: bool = True,
) -> dict[str, dict]:
    """row key -> {"seeds": {seed dir: [KPIs]}, "histories": {seed dir: progress rows}}: every
    finished run, or run's record, under ``runs`` (:func:`held_out_kpis`). A tqdm bar counts
    the runs (each: ``episodes`` held-out episodes)."""
    from tqdm import tqdm

    from policies.run_record import ARCHIVE_FILE

    def is_run(folder: Path) -> bool:
        return (folder / "checkpoint.pt").is_file() or (folder / ARCHIVE_FILE).is_file()

    found = {
        key: sorted(d for d in (runs / EVAL_ONLY.get(key, key)).glob("seed*") if is_run(d))
        for key, _ in rows
    }
    bar = tqdm(total=sum(map(len, found.values())), desc="eval runs", unit="run",
               disable=not progress)  # fmt: skip
    results = {}
    for key, _ in rows:
        entry = {"seeds": {}, "histories": {}, "iterations": {}}
        for run in found[key]:
            bar.set_postfix_str(f"{key}/{run.name}")
            kpis, iteration, why = held_out_kpis(
                run, config, episodes, seed, sample, masked=key == "masked"
            )
            bar.update(1)
            if kpis is None:  # a table row is of finished runs only
                print(f"{run}: skipped, {why}", file=sys.stderr)
                continue
            entry["seeds"][run.name] = kpis
            entry["iterations"][run.name] = iteration
            if (run / "progress.csv").is_file():
                entry["histories"][run.name] = read_csv(run / "progress.csv")
        if entry["seeds"]:
            results[key] = entry
    bar.close()
    return results


def convergence(histories: dict[str, list[dict]]) -> dict:
    """The runs' gain over their last quarter (mean over seeds, relative) in held-out deliveries
    (``eval/deliveries``, when the runs evaluated during training: ``--set eval_every=N --set
    eval_episodes=M``), else in their training episodes' deliveries; and whether every seed
    gained less than :data:`CONVERGED_GAIN`. ``seed_gains`` gives each seed's and
    ``gain_se`` the standard error of one seed's gain (its line's residuals, root mean square
    over the seeds), so a row "not flat" by one seed's noisy evaluations shows it."""
    for key, source in (("eval/deliveries", "held-out"), ("charts/deliveries", "training")):
        fits = {seed: last_quarter_fit(h, key) for seed, h in sorted(histories.items())}
        fits = {seed: fit for seed, fit in fits.items() if fit[0] == fit[0]}
        if fits:
            errors = [se for _, se in fits.values() if se == se]
            return {
                "last_quarter_gain": float(np.mean([g for g, _ in fits.values()])),
                "seed_gains": {seed: g for seed, (g, _) in fits.items()},
                "gain_se": float(np.sqrt(np.mean(np.square(errors)))) if errors else math.nan,
                "gain_source": source,
                "converged": all(g < CONVERGED_GAIN for g, _ in fits.values()),
            }
    return {"last_quarter_gain": math.nan, "seed_gains": {}, "gain_se": math.nan,
            "gain_source": "", "converged": False}  # fmt: skip


def table_rows(reference: dict[str, list[dict]], learned: dict[str, dict]) -> list[dict]:
    """One dict per row: label, key, mean, sd, seed_sd, unassigned, n, paper figures."""
    ceiling = CEILING if CEILING in reference else "oracle"
    oracle = (
        np.mean([k["deliveries"] for k in reference[ceiling]])
        if ceiling in reference
        else float("nan")
    )
    out = []
    for key, label in REFERENCE_ROWS:
        if key in reference:
            s = summarise_kpis(reference[key])
            out.append(
                {
                    "key": key,
                    "label": label,
                    "mean": s["deliveries"][0],
                    "sd": s["deliveries"][1],
                    "seed_sd": float("nan"),
                    "unassigned": s["unassigned_pct"][0],
                    "idle": s["idle_pct"][0],
                    "n": f"{len(reference[key])} ep",
                    "conflicts": s["conflicts"][0],
                }
            )
    for key, label in LEARNED_ROWS:
        if key not in learned:
            continue
        per_seed = learned[key]["seeds"]
        pooled = [k for kp in per_seed.values() for k in kp]
        s = summarise_kpis(pooled)
        seed_means = [np.mean([k["deliveries"] for k in kp]) for kp in per_seed.values()]
        out.append(
            {
                "key": key,
                "label": label,
                "mean": s["deliveries"][0],
                "sd": s["deliveries"][1],
                "seed_sd": mean_sd(seed_means)[1],
                "unassigned": s["unassigned_pct"][0],
                "idle": s["idle_pct"][0],
                "n": f"{len(per_seed)} seed{'s' * (len(per_seed) != 1)} x "
                f"{len(pooled) // max(len(per_seed), 1)} ep",
                "conflicts": s["conflicts"][0],
                "learned": True,
                "seed_means": {k: float(v) for k, v in zip(per_seed, seed_means, strict=True)},
                **convergence(learned[key].get("histories", {})),
            }
        )
    for row in out:
        row["of_oracle"] = row["mean"] / oracle if oracle == oracle and oracle > 0 else float("nan")
        paper = PAPER.get(row["key"])
        row["paper"] = paper
    return out


def percent_text(fraction: float) -> str:
    """A relative gain in percent, one decimal, signed (+ 0.0: no "-0.0" for a flat line)."""
    return f"{round(100 * fraction, 1) + 0.0:+.1f}"


def markdown(rows: list[dict], header: str = "") -> str:
    lines = [header] if header else []
    lines += [
        "| method | deliveries/ep (mean ± sd) | seed sd | × ceiling | unassigned % | idle % "
        "| conflicts/ep | runs | last-quarter gain | paper deliveries | paper unassigned % |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    footnote = ""
    for r in rows:
        paper = r["paper"]
        p_del = f"{paper[0]:.2f} ± {paper[1]:.2f}" if paper else ""
        p_un = f"{paper[2]:.2f}" if paper else ""
        seed_sd = f"{r['seed_sd']:.2f}" if r["seed_sd"] == r["seed_sd"] else ""
        gain = r.get("last_quarter_gain", float("nan"))
        gain_text = ""
        if gain == gain:
            mark = "" if r["gain_source"] == "held-out" else " †"
            gain_text = f"{percent_text(gain)} %{mark}"
            seeds, error = r.get("seed_gains", {}), r.get("gain_se", math.nan)
            # each seed's gain, then the standard error of one seed's (not of their mean):
            # "(+0.4 / +3.0, one seed ± 1.2; not flat)"
            notes = [" / ".join(percent_text(g) for g in seeds.values())] if len(seeds) > 1 else []
            if error == error:
                notes = [", ".join(notes + [f"{'one seed ' if notes else ''}± {100 * error:.1f}"])]
            notes += [] if r["converged"] else ["not flat"]
            gain_text += f" ({'; '.join(notes)})" if notes else ""
            if mark:
                footnote = (
                    "\n† in the training episodes' deliveries: those runs did not evaluate on "
                    "held-out worlds during training.\n"
                )
        lines.append(
            f"| {r['label']} | {r['mean']:.2f} ± {r['sd']:.2f} | {seed_sd} | "
            f"{r['of_oracle']:.3f} | {r['unassigned']:.2f} | {r['idle']:.1f} | "
            f"{r['conflicts']:.2f} | {r['n']} | {gain_text} | {p_del} | {p_un} |"
        )
    return "\n".join(lines) + "\n" + footnote


def per_world_deliveries(
    reference: dict[str, list[dict]], learned: dict[str, dict]
) -> dict[str, np.ndarray]:
    """row -> deliveries on each held-out world; a learned row's figure on a world is the mean
    over its training seeds.

    The worlds are the unit every row shares, so rows are paired world by world. A reference
    row is one run per world: repeating it once per training seed (as this table did up to
    2026-12-18) counted each world several times and narrowed the intervals against it by up to
    the square root of the seed count. Rows with different seed counts stay comparable this way;
    a learned row whose seeds were evaluated on different numbers of worlds is left out.
    """
    out = {k: np.array([e["deliveries"] for e in kp], float) for k, kp in reference.items()}
    for key, entry in learned.items():
        per_seed = [[e["deliveries"] for e in entry["seeds"][s]] for s in sorted(entry["seeds"])]
        if len({len(v) for v in per_seed}) == 1:
            out[key] = np.mean(np.asarray(per_seed, float), axis=0)
    return out


def paired_markdown(reference: dict[str, list[dict]], learned: dict[str, dict]) -> str:
    """Every row minus SCALE-COMM, minus the best no-message row, minus the auction (the
    decentralised rule a learned policy must beat: it talks too, in explicit bids) and, for a
    message row, minus the no-message row of the same memory (:func:`same_memory_baseline`),
    paired world
    by world (:func:`per_world_deliveries`), with 95 % Student t intervals over the worlds; a row
    is above/below another only if the interval excludes zero. The intervals are over worlds for
    these trained policies: how much training seeds differ is the table's "seed sd" column."""
    values = per_world_deliveries(reference, learned)
    no_message = {k: v.mean() for k, v in values.items() if k in NO_MESSAGE_ROWS}
    best = max(no_message, key=no_message.get) if no_message else None
    worlds = max((len(v) for v in values.values()), default=0)

    def versus(row, other):
        if other not in values or row == other:
            return "-"
        mean, low, high = paired_difference(values[row], values[other])
        verdict = "above" if low > 0 else "below" if high < 0 else "tied"
        base = values[other].mean()
        share = f"; {mean / base:+.1%}" if base > 0 else ""
        return f"{mean:+.2f} ({low:+.2f} .. {high:+.2f}, {verdict}{share})"

    lines = [
        f"Paired world by world ({worlds} held-out worlds; a learned row's figure on a world is "
        f"the mean over its seeds); the best no-message row is **{best}**.",
        "",
        "| row | mean | minus scalecomm (95 % CI) | minus best no-message (95 % CI) "
        "| minus auction (95 % CI) | minus no messages, same memory (95 % CI) |",
        "|---|---|---|---|---|---|",
    ]
    labels = dict(REFERENCE_ROWS + LEARNED_ROWS)
    for row in [k for k, _ in REFERENCE_ROWS + LEARNED_ROWS if k in values]:
        lines.append(
            f"| {labels[row]} | {values[row].mean():.2f} | {versus(row, 'scalecomm')} | "
            f"{versus(row, best)} | {versus(row, 'auction')} | "
            f"{versus(row, same_memory_baseline(row))} |"
        )
    return "\n".join(lines) + "\n"


def budgets_text(entry: dict) -> str:
    """A row's training budget: its seeds' iterations, e.g. "128" or "64, 128"."""
    return ", ".join(str(i) for i in sorted(set(entry["iterations"].values())))


def same_seeds(here: dict, there: dict) -> tuple[dict, dict]:
    """Two entries of one row cut to the seeds both have (both whole when they share none):
    a row at twice the budget is compared with the same training seeds at the budget."""
    shared = sorted(set(here["seeds"]) & set(there["seeds"]))
    if not shared:
        return here, there

    def cut(entry):
        return {part: {s: v for s, v in entry[part].items() if s in shared}
                for part in ("seeds", "iterations", "histories") if part in entry}  # fmt: skip

    return cut(here), cut(there)


def against_rows(learned: dict[str, dict], other: dict[str, dict]) -> list[dict]:
    """Each learned row that ``other`` (the rows of another runs root: the same table trained
    at another budget, say) has too: here minus there on the seeds both have
    (:func:`same_seeds`), paired world by world (a row's figure on a world is the mean over
    those seeds, as in :func:`paired_markdown`). Twice the budget tied with the budget is what
    "trained to convergence" means where a curve's last quarter is too noisy to say. A row
    either root lacks, or whose roots played other worlds, is left out; one whose roots share
    no seed compares all of each (its ``seeds_here`` and ``seeds_there`` differ)."""
    out = []
    for key, label in LEARNED_ROWS:
        if key not in learned or key not in other:
            continue
        mine, theirs = same_seeds(learned[key], other[key])
        here = per_world_deliveries({}, {key: mine}).get(key)
        there = per_world_deliveries({}, {key: theirs}).get(key)
        if here is None or there is None or len(here) != len(there):
            continue  # evaluated on other worlds: nothing to pair
        mean, low, high = paired_difference(here, there)
        out.append({
            "key": key, "label": label,
            "seeds_here": list(mine["seeds"]), "seeds_there": list(theirs["seeds"]),
            "iterations_here": budgets_text(mine), "iterations_there": budgets_text(theirs),
            "mean_here": float(here.mean()), "mean_there": float(there.mean()),
            "difference": mean, "low": low, "high": high,
            "verdict": "above" if low > 0 else "below" if high < 0 else "tied",
        })  # fmt: skip
    return out


def against_markdown(rows: list[dict], other_root: Path) -> str:
    """:func:`against_rows` as a markdown table."""
    lines = [
        f"Against `{other_root}` (the same rows, on the seeds both have, the same held-out "
        "worlds), paired world by world:",
        "",
        "| row | seeds | iterations here | mean here | iterations there | mean there "
        "| here minus there (95 % CI) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        seeds = ", ".join(r["seeds_here"])
        if r["seeds_here"] != r["seeds_there"]:  # none shared: every seed of each
            seeds = f"here {seeds}; there {', '.join(r['seeds_there'])}"
        lines.append(
            f"| {r['label']} | {seeds} | {r['iterations_here']} | {r['mean_here']:.2f} | "
            f"{r['iterations_there']} | {r['mean_there']:.2f} | {r['difference']:+.2f} "
            f"({r['low']:+.2f} .. {r['high']:+.2f}, {r['verdict']}) |"
        )
    if not rows:
        lines.append("| (no row of both roots on the same worlds) | | | | | | |")
    return "\n".join(lines) + "\n"


def plot_table(rows: list[dict], learned: dict[str, dict], path: str | Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(14, 5))
    ax_bar, ax_curve = fig.subplots(1, 2)
    labels = [r["label"] for r in rows]
    y = np.arange(len(rows))
    colors = ["#999999" if not r.get("learned") else "#1f77b4" for r in rows]
    ax_bar.barh(y, [r["mean"] for r in rows], xerr=[r["sd"] for r in rows], color=colors)
    ax_bar.set_yticks(y, labels, fontsize=8)
    ax_bar.invert_yaxis()
    lowest = min(r["mean"] - r["sd"] for r in rows)
    ax_bar.set_xlim(left=max(0.0, 5 * np.floor(lowest / 5) - 5))
    for yi, r in zip(y, rows, strict=True):
        ax_bar.text(r["mean"] + r["sd"] + 0.2, yi, f"{r['mean']:.2f}", va="center", fontsize=7)
    ax_bar.set_xlabel("deliveries / episode on held-out worlds (mean ± sd)")
    ax_bar.grid(axis="x", alpha=0.3)
    for key, label in LEARNED_ROWS:
        hist = learned.get(key, {}).get("histories", {})
        if not hist:
            continue
        n = min(len(h) for h in hist.values())
        x = [r["global_step"] / 1e6 for r in next(iter(hist.values()))[:n]]
        mean = np.mean([[r["charts/deliveries"] for r in h[:n]] for h in hist.values()], axis=0)
        ax_curve.plot(x, mean, label=label)
    ref = {r["key"]: r["mean"] for r in rows if not r.get("learned")}
    for key in ("greedy", "auction", CEILING):
        if key in ref:
            ax_curve.axhline(
                ref[key],
                ls="--",
                lw=0.8,
                color="k" if key == CEILING else "gray",
                label=f"{key} (held-out)",
            )
    ax_curve.set_xlabel("env steps (M)")
    ax_curve.set_ylabel("training deliveries / episode (sampled actions, mean over seeds)")
    ax_curve.grid(alpha=0.3)
    if ax_curve.get_legend_handles_labels()[0]:  # records without curves, no reference rows
        ax_curve.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def reference_kpis(
    config: WarehouseConfig, episodes: int, seed: int, cache: Path | None = None
) -> dict[str, list[dict]]:
    """Per-episode KPIs of the reference allocators of :data:`REFERENCE_ROWS`
    (sim_world.evaluate.run_episodes), cached in ``cache`` (JSON keyed by the settings)."""
    names = ",".join(name for name, _ in REFERENCE_ROWS)
    key = f"{world_fingerprint(config)}/{episodes}/{seed}/{names}"
    if cache is not None and cache.is_file():
        stored = json.loads(cache.read_text())
        if stored.get("key") == key:
            return stored["kpis"]
    kpis = {name: run_episodes(name, config, episodes, seed)[0] for name, _ in REFERENCE_ROWS}
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps({"key": key, "kpis": kpis}))
    return kpis


def mixed_phase1(runs: Path, learned: dict[str, dict]) -> list[str]:
    """A warning line for each row whose seeds began from different Phase I weights (a table
    grown across machines, :mod:`policies.run_archive`, whose Phase I was trained again by
    other code): the row then mixes two encoders, and its interval is not one recipe's."""
    import yaml

    from policies.run_record import ARCHIVE_FILE, weights_sha256

    lines = []
    for key, entry in learned.items():
        found = {}  # seed -> hash, where it can be known (a Phase I file missing: unknown)
        for name in entry["seeds"]:
            run = runs / EVAL_ONLY.get(key, key) / name
            if (run / ARCHIVE_FILE).is_file():
                digest = json.loads((run / ARCHIVE_FILE).read_text()).get("init_weights_sha256")
            else:
                config = yaml.safe_load((run / "config.yaml").read_text()) or {}
                digest = weights_sha256(config.get("init_ckpt") or "")
            if digest:
                found[name] = digest
        if len(set(found.values())) > 1:
            which = ", ".join(f"{n} {h[:12]}" for n, h in sorted(found.items()))
            lines.append(f"**Warning:** row `{key}`'s seeds began from different Phase I "
                         f"weights ({which}).")  # fmt: skip
    return lines


def write_table(
    runs: Path,
    world: WarehouseConfig,
    episodes: int,
    seed: int,
    command: str,
    sample: bool = False,
    reference: bool = True,
    out: Path | None = None,
    against: Path | None = None,
) -> str:
    """The throughput table of the PPO runs under ``runs`` (plus the reference rows, and with
    ``against`` each row paired with the same row of that runs root: :func:`against_markdown`);
    writes ``<out>.md``, ``<out>.json`` and ``<out>.png`` when ``out`` is given and returns the
    text."""
    cache = runs / "reference_kpis.json"
    ref = reference_kpis(world, episodes, seed, cache) if reference else {}
    learned = evaluate_runs(runs, world, episodes, seed, sample)
    rows = table_rows(ref, learned)
    text = markdown(
        rows,
        f"`{command}` ({world.layout}, {world.episode_steps}-step episodes, held-out "
        f"world seeds {seed}..{seed + episodes - 1})\n",
    )
    text += "\n" + paired_markdown(ref, learned)
    compared = None
    if against is not None:
        other = evaluate_runs(against, world, episodes, seed, sample, progress=False)
        compared = {"root": str(against), "rows": against_rows(learned, other)}
        text += "\n" + against_markdown(compared["rows"], against)
    text += "".join(f"\n{line}\n" for line in mixed_phase1(runs, learned))
    notes = [revisions_note(f"row `{key}`", [runs / EVAL_ONLY.get(key, key) / name
                                              for name in entry["seeds"]])
             for key, entry in learned.items()]  # fmt: skip
    text += "".join(f"\n- {note}\n" for note in notes if note)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".md").write_text(text)
        iterations = {k: v["iterations"] for k, v in learned.items()}
        payload = {"command": command, "rows": rows, "iterations": iterations}
        payload.update({"against": compared} if compared else {})
        out.with_suffix(".json").write_text(json.dumps(payload, indent=1))
        plot_table(rows, learned, out.with_suffix(".png"))
    return text
