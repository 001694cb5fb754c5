"""Every command block of README.md runs as written, in a scratch folder, and exits 0.

Commands that train or evaluate for minutes or hours run with tiny budgets appended (argparse
keeps the last value of a flag, ``--set`` adds to the earlier ones), so what is tested is that the
command as printed parses, starts, and works end to end. ``make demo`` runs its Makefile recipe
(``make`` itself would first bootstrap a venv). A few commands are not run, for the reason given in
``NOT_RUN``; a command in the README that no rule here covers fails the test, so a new command
cannot slip in untested.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.ros.conftest import PYTHON, REPO
from tests.ros.test_fleet_viz import assert_fleet_visible

pytestmark = pytest.mark.ros

TINY_SSL = (
    "--epochs 1 --steps 20 --no-progress --set data.episodes=2 --set data.eval_episodes=3 "
    "--set steps_per_epoch=2 --set batch_size=32"
)
TINY_TRAIN = (
    "--iterations 1 --no-progress --set num_envs=2 --set rollout_steps=16 --set epochs=1 "
    "--set minibatch_size=32 --set aux_steps=4 --set aux_copies=2 --set eval_episodes=0 "
    "--set pretrain.epochs=1 --set pretrain.copies=2 --set pretrain.steps=8 --set seq_len=8 "
    "--set world.episode_steps=20"
)
# command prefix -> flags appended to it
BUDGETS = {
    "scalecomm launch": "--steps 40 --no-progress",
    "scalecomm ssl": TINY_SSL,
    "python -m policies ssl": TINY_SSL,
    "scalecomm eval-repr": f"--seeds 0 --variants scalecomm {TINY_SSL}",
    "scalecomm train": TINY_TRAIN,
    "python -m policies train": TINY_TRAIN,
    "scalecomm train --resume": "--iterations 2 --no-progress",
    "scalecomm eval": "--episodes 1 --steps 20",
    "python -m sim_world.evaluate": "--episodes 2 --steps 30",
    "python -m sim_world.demo": "--steps 30",
    "python bench/reference_policies.py": "--episodes 1",
    "scalecomm archive": "--episodes 20",  # the final policy on 20 more episodes, not 10,000
}
RUN_AS_WRITTEN = (
    "scalecomm bandwidth",
    "scalecomm keygen",
    "export ",
    "scalecomm sim",
    "scalecomm agent",
    "scalecomm topic",
    "scalecomm record",
    "python -m policies export",
    "scalecomm export --untrained",
    "scalecomm figure",
    "scalecomm anchors",
)
NOT_RUN = {  # command prefix -> why it is not run here
    "make test": "it is this test suite",
    "make bench-repr": "a benchmark of about an hour (bench/, figures in BENCHMARKS.md)",
    "make bench-ppo": "a benchmark of several hours (bench/, figures in BENCHMARKS.md)",
    "make bench-marl": "a benchmark of days on 2 cores (bench/, figures in docs/marl.md)",
    "make bench-tables": "a benchmark of tens of CPU hours (bench/, figures in BENCHMARKS.md)",
    "make bench-anchors": "about 17 CPU hours of training (bench/, figures in docs/marl.md)",
    "make bench-convergence": "about 2.5 CPU hours of training (bench/, figures in docs/ppo.md)",
    "make plan-": (
        "measures every config of a benchmark for minutes; tests/policies/test_cost.py and "
        "test_tables_smoke.py run one-config plans of both runners"
    ),
    "tensorboard --logdir": "a web server that runs until it is stopped",
    "scalecomm train --help": "prints the usage (tests/policies/test_train_cli.py checks it)",
    "ray start": "starts Ray cluster daemons on a head and worker nodes",
    "scalecomm dashboard": (
        "serves until Ctrl-C on a fixed port; tests/ros/test_dashboard*.py run it on free ports"
    ),
    "python bench/ppo_table.py --ray-address": "needs the Ray cluster above",
    "scalecomm ship": "needs a finished table; tests/policies/test_ship.py runs it on a made one",
}


def _not_run(command: str) -> bool:
    return any(command.startswith(prefix) for prefix in NOT_RUN)


def readme_blocks() -> list[tuple[str, str]]:
    """(language, text) of every fenced block of README.md."""
    text = (REPO / "README.md").read_text()
    return [(m[1], m[2]) for m in re.finditer(r"^```(\w*)\n(.*?)^```", text, re.S | re.M)]


def commands(block: str) -> list[str]:
    """The block's commands: continuation lines joined, comments and blank lines dropped."""
    joined = re.sub(r"\\\n\s*", " ", block)
    out = []
    for line in joined.splitlines():
        code = line.split("  #")[0].split(" # ")[0].strip()
        if code and not code.startswith("#"):
            out.append(code)
    return out


def _makefile_recipe(target: str) -> list[str]:
    """The shell lines of a Makefile target's recipe, with $(PY) as this interpreter."""
    lines = (REPO / "Makefile").read_text().splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(f"{target}:"))
    recipe = []
    for line in lines[start + 1 :]:
        if not line.startswith("\t"):
            break
        recipe.append(line.strip())
    text = " ".join(ln[:-1] if ln.endswith("\\") else ln + "\n" for ln in recipe)
    return [ln.lstrip("@").replace("$(PY)", "python").strip() for ln in text.splitlines()]


def as_run(command: str) -> list[str]:
    """What the test runs for one README command (budgets appended, make recipes expanded)."""
    if _not_run(command):
        return []
    if command == "make demo":
        return [as_run(c)[0] for c in _makefile_recipe("demo")]
    if command.startswith("mkdir "):
        return [command]
    background = command.endswith("&")
    base = command.rstrip("&").strip()
    for prefix in sorted(BUDGETS, key=len, reverse=True):
        if base.startswith(prefix) or base.startswith(
            prefix.replace("scalecomm", "python -m scalecomm_ros.cli")
        ):
            base = f"{base} {BUDGETS[prefix]}"
            break
    else:
        if not base.startswith(RUN_AS_WRITTEN):
            pytest.fail(
                f"README command {command!r} is covered by no rule of tests/ros/test_readme.py"
            )
    return [base + (" &" if background else "")]


def _scratch(tmp_path: Path) -> dict[str, str]:
    """A scratch folder that sees the repository's files (outputs stay in it) and an environment
    whose `scalecomm` and `python` run this checkout."""
    work = tmp_path / "work"
    work.mkdir()
    for entry in REPO.iterdir():
        if entry.name == "results":
            # Copied, not linked: `scalecomm archive --to results/...` writes records, and a
            # link would write them into the checkout (a test's record once landed in git).
            shutil.copytree(entry, work / entry.name)
        elif entry.name not in (".git", "runs", "out", ".venv") and not entry.name.endswith(
            ".mcap"
        ):
            (work / entry.name).symlink_to(entry)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    # Wrappers, not symlinks: a symlinked venv python outside the venv does not find its packages.
    for name, run in (("python", ""), ("scalecomm", " -m scalecomm_ros.cli")):
        wrapper = bin_dir / name
        wrapper.write_text(f'#!/bin/sh\nexec {shlex.quote(PYTHON)}{run} "$@"\n')
        wrapper.chmod(0o755)
    return {"PATH": f"{bin_dir}:{os.environ['PATH']}", "WORK": str(work)}


def _files_under(folder: Path) -> dict[str, float]:
    """Each file under `folder` with its modification time: what a block must leave as it was."""
    return {str(f): f.stat().st_mtime for f in folder.rglob("*") if f.is_file()}


def test_readme_has_the_blocks_this_test_knows():
    blocks = readme_blocks()
    assert len(blocks) >= 6
    every = [c for lang, b in blocks if lang != "python" for c in commands(b)]
    assert "make demo" in every and any(c.startswith("scalecomm agent --id") for c in every)
    for command in every:
        as_run(command)  # fails for a command no rule covers


@pytest.mark.parametrize("index", range(len(readme_blocks())))
def test_readme_block_runs(index, tmp_path, ros_env):
    lang, block = readme_blocks()[index]
    scratch = _scratch(tmp_path)
    records_before = _files_under(REPO / "results")
    env = {**ros_env, "PATH": scratch["PATH"], "MPLBACKEND": "Agg", "PYTHONPATH": str(REPO)}
    env.pop("SCALECOMM_FLEET_KEY_FILE")  # a README reader has none: the block says how
    if lang == "python":
        run = subprocess.run(
            [PYTHON, "-c", block],
            cwd=scratch["WORK"],
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert run.returncode == 0, run.stdout + run.stderr
        return
    lines = [line for command in commands(block) for line in as_run(command)]
    if not lines:
        pytest.skip("only commands that are not run here: " + ", ".join(commands(block)))
    # Background nodes (the lines ending in &) are stopped when the block ends, by their PIDs.
    stop = "status=$?; kill -INT $(jobs -p) 2>/dev/null || true; wait || true; exit $status"
    script = f"set -e\ntrap '{stop}' EXIT\n"
    script += "\n".join(lines)
    run = subprocess.run(
        ["bash", "-c", script],
        cwd=scratch["WORK"],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, f"{script}\n--- stdout\n{run.stdout}\n--- stderr\n{run.stderr}"
    assert "Traceback" not in run.stderr, run.stderr
    assert _files_under(REPO / "results") == records_before, "a README block wrote into results/"
    if "make demo" in commands(block):
        # What a viewer opening the demo's recording gets (README "Seeing the fleet").
        assert_fleet_visible(Path(scratch["WORK"]) / "out" / "demo" / "demo_0.mcap")
