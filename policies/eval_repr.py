"""The representation table: SimCLR, MoCo, SwAV, SCALE-COMM and its three ablations, side by side
with the paper's Table "Comparison of communication representation metrics".

    scalecomm eval-repr --out runs/ssl_table              # paper settings, 3 seeds
    scalecomm eval-repr --seeds 0 --epochs 2 --out /tmp/t # quick look

Every variant trains on the same replay buffer D (training split) with the same config except its
method / ablation and seed, in one process; for each seed all variants advance one epoch at a
time in turn, so that the seconds per epoch compare under the same machine load. The metrics of
:mod:`policies.repr_metrics` are computed on the held-out evaluation split. Writes
``results.json`` (one record per variant and seed, appended as seeds finish; ``--resume`` skips
the runs already there), ``table.md``, ``table.csv`` and ``table.png`` to ``--out``, and prints
the Markdown table.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from policies.data import load_split
from policies.encoder import MessageEncoder
from policies.repr_metrics import (
    CLUSTERING,
    METRICS,
    PAPER_COLUMNS,
    RETRIEVAL,
    evaluate,
    in_frame_batches,
    shortcut_cross_agent_at_1,
)
from policies.ssl import ABLATIONS, SSLConfig, Trainer, write_outputs
from sim_world.config_io import apply_override, config_from_dict, config_to_dict
from sim_world.obs_layout import STEP_SHARED_FIELDS
from sim_world.stats import mean_sd

VARIANTS: dict[str, tuple[str, str, list[str]]] = {
    # key: (table label, method, ablation overrides)
    "simclr": ("SimCLR", "simclr", []),
    "moco": ("MoCo", "moco", []),
    "swav": ("SwAV", "swav", []),
    "scalecomm": ("SCALE-COMM", "scalecomm", []),
    "no_contrast": ("w/o Contrastive Alignment", "scalecomm", ABLATIONS["no_contrast"]),
    "no_proto": ("w/o Prototype Distillation", "scalecomm", ABLATIONS["no_proto"]),
    "no_curriculum": ("w/o Curriculum Scheduling", "scalecomm", ABLATIONS["no_curriculum"]),
}

PAPER: dict[str, tuple[float, float, float, float, float]] = {
    # R@1, Temp@1, ProtoNMI, ProbeAcc, CKA(m,z); paper Table "Comparison of communication
    # representation metrics" (40 episodes, 30 epochs); shown beside our PAPER_COLUMNS
    "simclr": (0.663, 0.040, 0.012, 0.894, 0.200),
    "moco": (0.678, 0.041, 0.028, 0.905, 0.566),
    "swav": (0.688, 0.040, 0.394, 0.377, 0.978),
    "scalecomm": (0.984, 0.046, 0.873, 0.995, 0.999),
    "no_contrast": (0.712, 0.041, 0.801, 0.934, 0.862),
    "no_proto": (0.961, 0.045, 0.392, 0.884, 0.983),
    "no_curriculum": (0.912, 0.040, 0.805, 0.927, 0.934),
}
REFERENCES: dict[str, str] = {
    # rows that are not in the paper: what the metrics give without any SSL training
    "untrained": "Untrained encoder (control)",
    "raw": "Raw observation (control)",
    "shortcut": "Step-shared features only (control)",
}
LABELS = {**{k: v[0] for k, v in VARIANTS.items()}, **REFERENCES}

PAPER_RUNTIME_OVERHEAD = 0.77
"""SCALE-COMM's runtime over the lighter baselines in the paper (+77%; CPU +82%)."""
PAPER_CPU_OVERHEAD = 0.82


def variant_config(base: SSLConfig, variant: str, seed: int) -> SSLConfig:
    _, method, overrides = VARIANTS[variant]
    data = config_to_dict(base)
    for item in [f"method={method}", f"seed={seed}", *overrides]:
        apply_override(data, item)
    return config_from_dict(SSLConfig, data)


class RawObservation(nn.Module):
    """The standardised flat observation as both "latent" and (row-normalised) "message"."""

    def __init__(self, flat: torch.Tensor):
        super().__init__()
        self.mean, self.std = flat.mean(0), flat.std(0).clamp(min=1e-6)

    def forward(self, flat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = (flat - self.mean) / self.std
        return x, F.normalize(x, dim=1)


def reference_metrics(
    eval_buf, base: SSLConfig, seed: int, metric_seed: int, probe_fraction: float
) -> dict[str, dict[str, float]]:
    """The control rows: an untrained encoder (initialised with ``seed``), the raw observation,
    and cross-agent retrieval by the features every robot of a step shares (the other columns of
    that row are NaN: it is not a representation)."""
    torch.manual_seed(seed)
    untrained = MessageEncoder(eval_buf.layout, base.encoder)
    raw = RawObservation(torch.from_numpy(eval_buf.flat_observations()))
    out = {}
    for name, model in (("untrained", untrained), ("raw", raw)):
        out[name] = evaluate(
            model, eval_buf, base.augment, None, num_clusters=base.loss.num_prototypes,
            seed=metric_seed, probe_fraction=probe_fraction,
        )  # fmt: skip
    out["shortcut"] = shortcut_metrics(eval_buf, metric_seed)
    return out


def shortcut_metrics(buffer, seed: int) -> dict[str, float]:
    """Cross-agent R@1 (whole set and in batches) of retrieval by the step-shared features."""
    layout = buffer.layout
    columns = [layout.self_index(n) for n in STEP_SHARED_FIELDS if n in layout.self_fields]
    shared = buffer["obs_self"][:, columns].astype(np.float64)
    ids = buffer["episode"], buffer["step"], buffer["agent"]

    def batch(rows):
        return shortcut_cross_agent_at_1(shared[rows], *(a[rows] for a in ids))

    out = dict.fromkeys(METRICS, float("nan"))
    out["R@1 agent"] = shortcut_cross_agent_at_1(shared, *ids)
    out["R@1 agent/192"] = in_frame_batches(batch, ids[0], ids[1], seed=seed)
    return out


def run_table(
    base: SSLConfig,
    seeds: list[int],
    variants: list[str],
    out: Path,
    metric_seed: int = 0,
    probe_fraction: float = 0.7,
    resume: bool = False,
    keep_runs: bool = True,
    backend: str = "serial",
    ray_address: str | None = None,
    threads: int | None = None,
) -> list[dict]:
    """Train and evaluate every (seed, variant) as a grid of one task per seed (all variants of
    a seed interleaved in it, :func:`run_seed`); returns the records (also in results.json).
    With ``resume`` the seeds finished before are kept (their task's stored result)."""
    from policies.grid import RESULT_FILE, Task, report, run_grid

    out.mkdir(parents=True, exist_ok=True)
    # Each run's torch threads are the CPUs its grid task reserves: --threads-per-run, else the
    # config's own count (--set threads=N), else 1.
    threads = threads or (base.threads if base.threads > 0 else 1)
    base.threads = threads
    if not base.data.cache_dir:
        base.data.cache_dir = str(out / "data")
    train_buf, eval_buf = load_split(base.data, "train"), load_split(base.data, "eval")  # cached
    print(
        f"D: {len(train_buf)} rows ({train_buf.num_episodes} episodes); held-out: "
        f"{len(eval_buf)} rows ({eval_buf.num_episodes} episodes), "
        f"{eval_buf.num_categories} task categories"
    )
    tasks = []
    for seed in seeds:
        folder = out / "seeds" / f"seed{seed}"
        if not resume:
            (folder / RESULT_FILE).unlink(missing_ok=True)
        kwargs = {"config": config_to_dict(base), "seed": seed, "variants": list(variants),
                  "out": str(out), "metric_seed": metric_seed, "probe_fraction": probe_fraction,
                  "keep_runs": keep_runs}  # fmt: skip
        tasks.append(
            Task(f"seed{seed}", "policies.eval_repr:run_seed", kwargs, str(folder),
                 log=str(folder / "log.txt"))
        )  # fmt: skip
    outcomes = run_grid(tasks, backend, ray_address, threads, desc="phase I seeds")
    for line in report(outcomes):
        print(line)
    records = [r for o in outcomes.values() if o.ok for r in o.result]
    (out / "results.json").write_text(
        json.dumps({"config": config_to_dict(base), "records": records}, indent=1)
    )
    return records


def run_seed(
    config: dict,
    seed: int,
    variants: list[str],
    out: str,
    metric_seed: int,
    probe_fraction: float,
    keep_runs: bool,
) -> list[dict]:
    """One seed of the table: the control rows, then every variant trained (epochs interleaved)
    and scored on the held-out buffer; the records of that seed."""
    base = config_from_dict(SSLConfig, config)
    train_buf, eval_buf = load_split(base.data, "train"), load_split(base.data, "eval")
    records = [
        {
            "variant": name,
            "seed": seed,
            **metrics,
            "seconds_per_epoch": float("nan"),
            "cpu_seconds_per_epoch": float("nan"),
        }  # fmt: skip
        for name, metrics in reference_metrics(
            eval_buf, base, seed, metric_seed, probe_fraction
        ).items()
    ]
    trainers = {v: Trainer(variant_config(base, v, seed), train_buf) for v in variants}
    train_interleaved(trainers, base.epochs, seed)
    for variant, trainer in trainers.items():
        result = trainer.result()
        metrics = evaluate(
            result.method.online, eval_buf, result.config.augment, result.method.prototypes(),
            num_clusters=result.config.loss.num_prototypes, seed=metric_seed,
            probe_fraction=probe_fraction,
        )  # fmt: skip
        if keep_runs:
            write_outputs(result, Path(out) / "runs" / variant / f"seed{seed}")
        records.append(_record(variant, seed, metrics, result))
        shown = ", ".join(f"{k} {metrics[k]:.3f}" for k in PAPER_COLUMNS.values())
        print(f"[seed {seed}] {variant}: {shown}; {result.seconds_per_epoch:.2f} s/epoch")
    return records


def train_interleaved(trainers: dict[str, Trainer], epochs: int, seed: int) -> None:
    """All variants of a seed advance epoch by epoch in turn, so that changes in machine load
    hit every method alike and the seconds per epoch compare."""
    for epoch in range(epochs):
        for trainer in trainers.values():
            trainer.run_epoch()
        if trainers and (epoch + 1) % 5 == 0:
            print(f"[seed {seed}] epoch {epoch + 1}/{epochs}", flush=True)


def _record(variant: str, seed: int, metrics: dict, result) -> dict:
    return {
        "variant": variant,
        "seed": seed,
        **metrics,
        "seconds_per_epoch": result.seconds_per_epoch,
        "cpu_seconds_per_epoch": result.cpu_seconds_per_epoch,
        "final_loss": result.history[-1]["loss/total"],
    }


def summarise(records: list[dict]) -> dict[str, dict[str, tuple[float, float, int]]]:
    """variant -> column -> (mean, sample sd (sim_world.stats; 0 for one seed), seeds)."""
    columns = [*METRICS, "seconds_per_epoch", "cpu_seconds_per_epoch"]
    summary: dict[str, dict[str, tuple[float, float, int]]] = {}
    for variant in LABELS:
        rows = [r for r in records if r["variant"] == variant]
        if not rows:
            continue
        summary[variant] = {}
        for col in columns:
            values = [r.get(col, np.nan) for r in rows]
            mean, sd = mean_sd(values)
            summary[variant][col] = (mean, sd if len(values) > 1 else 0.0, len(values))
    return summary


def runtime_ratios(summary) -> dict[str, float]:
    """SCALE-COMM seconds per epoch over SimCLR's (wall and CPU), when both ran."""
    if "scalecomm" not in summary or "simclr" not in summary:
        return {}
    s, b = summary["scalecomm"], summary["simclr"]
    return {
        "wall": s["seconds_per_epoch"][0] / b["seconds_per_epoch"][0],
        "cpu": s["cpu_seconds_per_epoch"][0] / b["cpu_seconds_per_epoch"][0],
    }


def _cell(cols: dict, metric: str, paper: tuple | None) -> str:
    mean, sd, _ = cols[metric]
    if mean != mean:
        return "-"
    paper_names = list(PAPER_COLUMNS)
    paper_value = ""
    if paper is not None and metric in PAPER_COLUMNS.values():
        paper_value = f" ({paper[paper_names.index(_paper_name(metric))]:.3f})"
    return f"{mean:.3f} ± {sd:.3f}{paper_value}"


def _paper_name(metric: str) -> str:
    return next(name for name, ours in PAPER_COLUMNS.items() if ours == metric)


def _rows(summary, columns, runtime: bool) -> list[str]:
    lines = []
    for variant, cols in summary.items():
        label = ("&nbsp;&nbsp;" if variant.startswith("no_") else "") + LABELS[variant]
        cells = [_cell(cols, m, PAPER.get(variant)) for m in columns]
        if runtime:
            sec = cols["seconds_per_epoch"]
            cells += (
                ["-", "-"]
                if variant in REFERENCES
                else [f"{sec[0]:.2f} ± {sec[1]:.2f}", f"{cols['cpu_seconds_per_epoch'][0]:.2f}"]
            )
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def markdown_table(summary, command: str = "") -> str:
    seeds = max((v["R@1 view"][2] for v in summary.values()), default=0)
    paper = ", ".join(f"{ours} for the paper's {theirs}" for theirs, ours in PAPER_COLUMNS.items())
    lines = [
        f"Ours: mean ± sd over {seeds} seed(s); the paper's value in parentheses ({paper}). "
        "Control rows (not in the paper) score an untrained encoder, the standardised raw "
        "observation, and retrieval by the step-shared features alone.",
        "",
        "| Model | " + " | ".join(RETRIEVAL) + " | s/epoch | CPU s/epoch |",
        "|---" * (len(RETRIEVAL) + 3) + "|",
        *_rows(summary, RETRIEVAL, runtime=True),
        "",
        "| Model | " + " | ".join(CLUSTERING) + " |",
        "|---" * (len(CLUSTERING) + 1) + "|",
        *_rows({k: v for k, v in summary.items() if k != "shortcut"}, CLUSTERING, runtime=False),
    ]
    ratios = runtime_ratios(summary)
    if ratios:
        lines += [
            "",
            f"Runtime: SCALE-COMM / SimCLR seconds per epoch = {ratios['wall']:.2f} wall "
            f"({100 * (ratios['wall'] - 1):+.0f}%), {ratios['cpu']:.2f} CPU "
            f"({100 * (ratios['cpu'] - 1):+.0f}%); the paper: +{100 * PAPER_RUNTIME_OVERHEAD:.0f}% "
            f"runtime, +{100 * PAPER_CPU_OVERHEAD:.0f}% CPU; our goal: at most +25%.",
        ]
    if command:
        lines += ["", f"Command: `{command}`"]
    return "\n".join(lines) + "\n"


def write_csv(summary, path: Path) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        header = ["variant"]
        for m in [*METRICS, "seconds_per_epoch", "cpu_seconds_per_epoch"]:
            header += [f"{m} mean", f"{m} sd"]
        writer.writerow(header + ["seeds"] + [f"paper {m}" for m in PAPER_COLUMNS])
        for variant, cols in summary.items():
            row = [variant]
            for m in [*METRICS, "seconds_per_epoch", "cpu_seconds_per_epoch"]:
                row += [f"{cols[m][0]:.6f}", f"{cols[m][1]:.6f}"]
            paper = PAPER.get(variant, (float("nan"),) * len(PAPER_COLUMNS))
            writer.writerow(row + [cols["R@1 view"][2]] + list(paper))


def plot_table(summary, path: Path) -> None:
    """One panel per metric (methods as bars, the paper's value as a red tick where it has one,
    the controls as dashed lines) and one for the seconds per epoch."""
    from matplotlib.figure import Figure

    variants = [v for v in summary if v in VARIANTS]
    x = np.arange(len(variants))
    panels = len(METRICS) + 1
    cols = 4
    rows = -(-panels // cols)
    fig = Figure(figsize=(4.2 * cols, 3.8 * rows))
    axes = fig.subplots(rows, cols).ravel()
    for i, metric in enumerate(METRICS):
        axis = axes[i]
        means = [summary[v][metric][0] for v in variants]
        sds = [summary[v][metric][1] for v in variants]
        axis.bar(x, means, yerr=sds, capsize=3, color="tab:blue")
        if metric in PAPER_COLUMNS.values():
            k = list(PAPER_COLUMNS).index(_paper_name(metric))
            axis.scatter(x, [PAPER[v][k] for v in variants], color="tab:red", zorder=3,
                         marker="_", s=300, label="paper")  # fmt: skip
        for ref, style in (("untrained", ":"), ("raw", "--"), ("shortcut", "-.")):
            value = summary.get(ref, {}).get(metric, (np.nan,))[0]
            if value == value:
                axis.axhline(value, ls=style, color="gray", lw=1, label=LABELS[ref])
        axis.set_title(metric)
        axis.set_ylim(0, 1.05)
    runtime = [summary[v]["seconds_per_epoch"][0] for v in variants]
    axes[len(METRICS)].bar(x, runtime, color="tab:gray")
    axes[len(METRICS)].set_title("seconds / SSL epoch")
    for axis in axes[:panels]:
        axis.set_xticks(x, [LABELS[v].replace("w/o ", "w/o\n") for v in variants],
                        rotation=60, ha="right", fontsize=7)  # fmt: skip
        axis.grid(axis="y", alpha=0.3)
    for axis in axes[panels:]:
        axis.axis("off")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def write_table(records: list[dict], out: Path, command: str = "") -> str:
    summary = summarise(records)
    text = markdown_table(summary, command)
    (out / "table.md").write_text(text)
    write_csv(summary, out / "table.csv")
    plot_table(summary, out / "table.png")
    return text
