"""Grids of independent runs (method x seed x scenario): serially, on a local Ray, or a Ray cluster.

Every table of the project is such a grid. A :class:`Task` names a function by its import path
(``"package.module:function"``), its JSON-able keyword arguments and the run's output folder;
:func:`run_grid` runs the tasks and returns what each returned (or the error it ended with):

* ``backend="serial"``: one after the other in this process;
* ``backend="ray"`` (the tables' default): one Ray task each, on a local Ray with this machine's
  cores (``address`` None) or on the cluster at ``address`` (``"auto"`` on a cluster node, or
  ``"HEAD_IP:6379"``); each task asks for ``threads`` CPUs and sets torch to that many threads,
  so tasks do not oversubscribe a node. A task runs in the driver's working directory, so the
  relative run folders of the tables mean the same on every node: on a cluster the checkout
  must sit at the same path on a filesystem every node shares (the runs write their
  checkpoints there, as they do locally).

A task with a ``log`` file sends its output there (appended, with the traceback if it fails),
on either backend: the grid's progress bar stays readable and a failed run on a remote node can
be read afterwards.

A task whose folder holds ``grid_result.json`` (written when it succeeded) is finished: a resumed
grid skips it and returns the stored result. A task that raises is retried ``retries`` times, then
reported (``Outcome.error``) without stopping the others. One progress bar covers the grid.
``on_done(task, outcome)``, when given, is called in this process as each task ends (not for
the finished ones skipped): a caller records each run while the grid goes on, so a grid cut
short (the end of a session, a machine replaced) keeps what it finished.

Runs are deterministic given their seeds and thread count, so a grid gives the same results
whichever backend ran it (tested on a tiny grid, serial against local Ray).
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import sys
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

RESULT_FILE = "grid_result.json"
BACKENDS = ("serial", "ray")


@dataclass(frozen=True)
class Task:
    """One run of a grid."""

    key: str
    """Unique name of the run (shown in the progress bar and the report)."""
    fn: str
    """``"package.module:function"`` the run calls with ``kwargs``; it returns a JSON-able value."""
    kwargs: dict = field(default_factory=dict)
    """JSON-able keyword arguments of ``fn``."""
    out: str = ""
    """The run's output folder: where ``fn`` writes and where the grid records the result
    ('' = none: the caller decides itself which runs are finished)."""
    log: str = ""
    """File the run's stdout and stderr are appended to ('' = the console)."""


@dataclass
class Outcome:
    """What became of one task."""

    key: str
    result: Any = None
    """``fn``'s return value (None if it failed)."""
    error: str = ""
    """The last line of the error it failed with, after its retries ('' if it succeeded)."""
    skipped: bool = False
    """It had finished in an earlier run of the grid."""

    @property
    def ok(self) -> bool:
        return not self.error


def stored_result(task: Task) -> tuple[bool, Any]:
    """(finished, result) from the task's ``grid_result.json``."""
    path = Path(task.out) / RESULT_FILE
    if not task.out or not path.is_file():
        return False, None
    return True, json.loads(path.read_text())["result"]


def execute(task: Task, threads: int = 1, cwd: str | None = None) -> Any:
    """Run one task here (what a Ray worker runs too): in ``cwd`` (the driver's working
    directory) when this node has it, torch on ``threads`` threads, output to ``task.log``,
    then ``fn(**kwargs)``; its result is stored in the task's folder."""
    if cwd and Path(cwd).is_dir():
        os.chdir(cwd)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    import torch

    torch.set_num_threads(threads)
    module, _, name = task.fn.partition(":")
    with _output_to(task.log):
        result = getattr(importlib.import_module(module), name)(**task.kwargs)
    if task.out:
        Path(task.out).mkdir(parents=True, exist_ok=True)
        payload = {"key": task.key, "fn": task.fn, "kwargs": task.kwargs, "result": result}
        (Path(task.out) / RESULT_FILE).write_text(json.dumps(payload, indent=1))
    return result


@contextlib.contextmanager
def _output_to(log: str):
    """stdout and stderr appended to ``log`` (and the traceback of a failure); no-op for ''."""
    if not log:
        yield
        return
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a", buffering=1) as out:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            try:
                yield
            except BaseException:
                traceback.print_exc(file=out)
                raise


def _last_line(err: BaseException) -> str:
    lines = "".join(traceback.format_exception_only(type(err), err)).strip().splitlines()
    return lines[-1] if lines else type(err).__name__


def _failure(task: Task, err: BaseException) -> str:
    return _last_line(err) + (f" (log: {task.log})" if task.log else "")


def connect_ray(address: str | None) -> None:
    """ray.init on a local Ray (``address`` None) or a cluster, unless connected already.
    ValueError in one line for what the pinned plain ``ray`` cannot do."""
    import ray

    if address and address.startswith("ray://"):
        raise ValueError(
            f"--ray-address {address}: ray:// needs Ray Client, which the plain 'ray' package "
            "does not include; run the table on a cluster node with --ray-address auto (or "
            "HEAD_IP:6379)"
        )
    if ray.is_initialized():
        return
    ray.init(address=address, include_dashboard=False, log_to_driver=False,
             configure_logging=False)  # fmt: skip


OnDone = Callable[[Task, "Outcome"], None]
"""What a grid's caller does with each task as it ends (:func:`run_grid`)."""


def _ended(on_done: OnDone | None, task: Task, outcome: Outcome) -> None:
    """Hand an ended task to the caller; a callback that fails is reported in one line and
    the grid goes on (its caller records the whole grid again when it ends)."""
    if on_done is None:
        return
    try:
        on_done(task, outcome)
    except Exception as err:
        print(f"{task.key}: ended, but its caller's step after it failed: {_last_line(err)}",
              file=sys.stderr)  # fmt: skip


def _run_serial(tasks, threads, retries, bar, on_done=None) -> dict[str, Outcome]:
    out = {}
    for task in tasks:
        for attempt in range(retries + 1):
            try:
                out[task.key] = Outcome(task.key, execute(task, threads))
                break
            except Exception as err:  # a run's own failure: retried, then reported
                if attempt == retries:
                    out[task.key] = Outcome(task.key, error=_failure(task, err))
        _ended(on_done, task, out[task.key])
        bar.update(1)
    return out


def _run_ray(tasks, threads, retries, bar, address, on_done=None) -> dict[str, Outcome]:
    import ray

    connect_ray(address)
    remote = ray.remote(num_cpus=threads, max_retries=retries, retry_exceptions=True)(execute)
    cwd = os.getcwd()
    pending = {remote.remote(task, threads, cwd): task for task in tasks}
    out = {}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        task = pending.pop(done[0])
        try:
            out[task.key] = Outcome(task.key, ray.get(done[0]))
        except Exception as err:  # the task failed after its retries
            cause = getattr(err, "cause", None) or err
            out[task.key] = Outcome(task.key, error=_failure(task, cause))
        _ended(on_done, task, out[task.key])
        bar.update(1)
    return out


def run_grid(
    tasks: Sequence[Task],
    backend: str = "serial",
    address: str | None = None,
    threads: int = 1,
    retries: int = 1,
    progress: bool = True,
    desc: str = "grid",
    on_done: OnDone | None = None,
) -> dict[str, Outcome]:
    """Run every unfinished task; returns key -> :class:`Outcome` for all of them, in order.
    ``on_done(task, outcome)``: called here as each task that ran ends."""
    from tqdm import tqdm

    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "serial" and address:
        raise ValueError(f"--ray-address {address} needs --backend ray, not serial")
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise ValueError("grid task keys must be unique")
    outcomes, todo = {}, []
    for task in tasks:
        finished, result = stored_result(task)
        if finished:
            outcomes[task.key] = Outcome(task.key, result, skipped=True)
        else:
            todo.append(task)
    bar = tqdm(total=len(tasks), initial=len(outcomes), desc=desc, unit="run",
               disable=not progress)  # fmt: skip
    if backend == "serial":
        outcomes.update(_run_serial(todo, threads, retries, bar, on_done))
    elif todo:
        outcomes.update(_run_ray(todo, threads, retries, bar, address, on_done))
    bar.close()
    return {key: outcomes[key] for key in keys}


def add_grid_arguments(parser) -> None:
    """--backend, --ray-address, --threads-per-run: how a table's grid runs."""
    parser.add_argument(
        "--backend", choices=BACKENDS, default="ray",
        help="ray (default): Ray tasks, on a local Ray with this machine's cores or the "
        "cluster of --ray-address; serial: one run after another in this process",
    )  # fmt: skip
    parser.add_argument(
        "--ray-address", default=None,
        help="a Ray cluster: 'auto' on a node of it, or HEAD_IP:6379 (default: a local Ray)",
    )  # fmt: skip
    from sim_world.arguments import count

    parser.add_argument(
        "--threads-per-run", type=count(), default=None,
        help="torch threads of each run, and the CPUs each Ray task reserves (default: 1, or "
        "the threads a --set of the run config asks for)",
    )  # fmt: skip


def refuse_bad_grid_arguments(parser, args) -> None:
    """The flags of :func:`add_grid_arguments` that cannot go together, refused before anything
    starts (the parser's one ``error:`` line, exit 2)."""
    if args.backend == "serial" and args.ray_address:
        parser.error(f"--ray-address {args.ray_address} needs --backend ray, not serial")


TIMING_FIELDS = ("run", "wall_s", "cpu_s")


def record_timing(path: str | Path, tasks: Sequence[Task], outcomes: dict[str, Outcome]) -> None:
    """Add the runs trained now (tasks whose result has ``wall_s`` and ``cpu_s``, as
    :func:`policies.cli.timed_command` returns) to the CSV at ``path``; a file of another header
    is rewritten with these columns (what it lacks left empty)."""
    import csv

    path = Path(path)
    rows = list(csv.DictReader(open(path))) if path.exists() else []
    for task in tasks:
        outcome = outcomes[task.key]
        if outcome.ok and not outcome.skipped and isinstance(outcome.result, dict):
            wall, cpu = outcome.result.get("wall_s"), outcome.result.get("cpu_s")
            rows.append({"run": task.key, "wall_s": f"{wall:.1f}", "cpu_s": f"{cpu:.1f}"})
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, TIMING_FIELDS, restval="", extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def cpu_hours(path: str | Path) -> tuple[float, int]:
    """(CPU hours, runs) of the timing CSV at ``path``: what a grid has cost so far."""
    import csv

    path = Path(path)
    rows = list(csv.DictReader(open(path))) if path.exists() else []
    cpu = [float(r["cpu_s"]) for r in rows if r.get("cpu_s")]
    return sum(cpu) / 3600.0, len(cpu)


def resume_notes(runs: Sequence[tuple[str, str | Path]]) -> list[str]:
    """One line per run (key, folder) that will resume a run another code revision began
    (:func:`policies.checkpoint.resume_note`): a resumed grid says so before it runs."""
    from policies.checkpoint import resume_note

    notes = []
    for key, folder in runs:
        note = resume_note(folder)
        if note:
            notes.append(f"resume: {key} {note}")
    return notes


def report(outcomes: dict[str, Outcome]) -> list[str]:
    """One line per failed run; an empty list when every run succeeded."""
    return [f"! {o.key} failed: {o.error}" for o in outcomes.values() if not o.ok]
