"""What marks a folder as a run's record (:mod:`policies.run_archive`), and the hash of the Phase
I weights a run began from: the little the figure, the cost report and the throughput table
need to read records, kept apart from the archiving, which reads them all."""

from __future__ import annotations

import json
from pathlib import Path

ARCHIVE_FILE = "archive.json"
"""A record's own facts (see :mod:`policies.run_archive`); its presence marks a folder a record."""


def weights_sha256(path: str) -> str:
    """A hash of the tensors of the Phase I checkpoint a run started from ('' for none, or one
    no longer there): a table's later seeds, trained on another machine from a Phase I trained
    again, can be checked to start from the same encoder as the recorded ones. The tensors
    alone: two trainings of the same Phase I give identical tensors in files that differ (the
    file records where it was written)."""
    import hashlib

    import torch

    if not path or not Path(path).is_file():
        return ""
    digest = hashlib.sha256()

    def walk(value, key: str) -> None:
        if isinstance(value, dict):
            for k in sorted(value, key=str):
                walk(value[k], f"{key}/{k}")
        elif torch.is_tensor(value):
            digest.update(key.encode())
            digest.update(value.detach().cpu().contiguous().numpy().tobytes())

    walk(torch.load(path, map_location="cpu", weights_only=False), "")
    return digest.hexdigest()


def run_cpu_seconds(folder: Path) -> tuple[float, bool]:
    """(CPU seconds, every step counted) of the learning steps of one run folder or record:
    the sum of its ``progress.csv`` ``time/cpu_s`` over every session it spanned, or what its
    record kept (a record's ``progress.csv`` is cut to the evaluations). Steps logged before the
    column existed are not counted."""
    from policies.learning_curves import read_csv

    record = Path(folder) / ARCHIVE_FILE
    if record.is_file():
        facts = json.loads(record.read_text())
        return float(facts["cpu_s"]), bool(facts["cpu_s_complete"])
    cpu = [row.get("time/cpu_s", float("nan")) for row in read_csv(Path(folder) / "progress.csv")]
    counted = [c for c in cpu if c == c]  # NaN: a step from before the column
    return float(sum(counted)), len(counted) == len(cpu)


def revisions_note(name: str, folders) -> str:
    """Which code revisions began the records among ``folders`` (each record's first entry in
    ``archive.json`` "revisions"), when more than one did: a figure or table grows seed by seed
    across sessions, and its reader should see where the seeds' code differs. '' when one
    revision began them all, or no folder is a record."""
    began: dict[str, list[str]] = {}
    for folder in folders:
        record = Path(folder) / ARCHIVE_FILE
        if not record.is_file():
            continue
        revisions = json.loads(record.read_text()).get("revisions") or [[0, "unknown"]]
        began.setdefault(str(revisions[0][1])[:12], []).append(Path(folder).name)
    if len(began) < 2:
        return ""
    parts = "; ".join(f"{rev}: {', '.join(seeds)}" for rev, seeds in sorted(began.items()))
    return f"{name}: its seeds were begun by {len(began)} code revisions ({parts})"
