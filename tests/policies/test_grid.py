"""The grid runner: finished runs are skipped, a failing run is retried once then reported
without losing the others, and serial and local-Ray runs of the same grid give the same results."""

from __future__ import annotations

import json

import numpy as np
import pytest

from policies.grid import RESULT_FILE, Task, run_grid

TINY_PPO = ["--iterations", "1", "--no-progress", "--set", "num_envs=2", "--init", "scratch",
            "--set", "rollout_steps=16", "--set", "epochs=1", "--set", "minibatch_size=32",
            "--set", "aux_steps=4", "--set", "aux_copies=2", "--set", "world.episode_steps=16",
            "--set", "tensorboard=false"]  # fmt: skip


def flaky(name: str, fail_times: int, tmp: str) -> str:
    """A grid task that fails its first ``fail_times`` calls (counted in a file)."""
    from pathlib import Path

    counter = Path(tmp) / f"{name}.calls"
    calls = int(counter.read_text()) if counter.exists() else 0
    counter.write_text(str(calls + 1))
    print(f"{name}: call {calls + 1}")
    if calls < fail_times:
        raise RuntimeError(f"{name} failed on call {calls + 1}")
    return f"{name} ok after {calls + 1} calls"


def _flaky_grid(tmp_path):
    def task(name, fail_times):
        return Task(name, "tests.policies.test_grid:flaky",
                    {"name": name, "fail_times": fail_times, "tmp": str(tmp_path)},
                    out=str(tmp_path / name), log=str(tmp_path / name / "log.txt"))  # fmt: skip

    return [task("steady", 0), task("once", 1), task("broken", 5)]


def _check_retries_and_resume(tmp_path, backend):
    grid = _flaky_grid(tmp_path)
    ended = []

    def note(task, outcome):
        ended.append((task.key, outcome.ok))

    out = run_grid(grid, backend=backend, progress=False, on_done=note)
    assert sorted(ended) == [("broken", False), ("once", True), ("steady", True)]  # each, once
    assert out["steady"].ok and out["once"].result == "once ok after 2 calls"
    assert not out["broken"].ok and "broken failed on call 2" in out["broken"].error
    assert str(tmp_path / "broken" / "log.txt") in out["broken"].error  # where to read why
    log = (tmp_path / "broken" / "log.txt").read_text()
    assert "broken: call 1" in log and "broken: call 2" in log and "Traceback" in log
    assert (tmp_path / "once" / RESULT_FILE).is_file()
    ended.clear()
    again = run_grid(grid, backend=backend, progress=False, on_done=note)  # a resumed grid
    assert ended == [("broken", False)]  # the finished runs skipped are not handed on again
    assert again["once"].skipped and again["once"].result == "once ok after 2 calls"
    assert not again["broken"].skipped and not again["broken"].ok
    assert (tmp_path / "steady.calls").read_text() == "1"  # a finished run is not run again


def test_retries_once_reports_failures_and_skips_finished_runs(tmp_path):
    _check_retries_and_resume(tmp_path, "serial")


def test_each_run_is_handed_to_its_caller_as_it_ends_and_a_failing_callback_stops_nothing(
    tmp_path, capsys
):
    seen = []

    def ended(task, outcome):
        # "steady" ends before "once" begins: its caller can record it before the grid goes on
        seen.append((task.key, (tmp_path / "once.calls").exists()))
        if task.key == "once":
            raise OSError("disk full")

    out = run_grid(_flaky_grid(tmp_path), backend="serial", progress=False, on_done=ended)
    assert seen == [("steady", False), ("once", True), ("broken", True)]
    assert out["broken"].error and (tmp_path / "broken.calls").read_text() == "2"  # went on
    err = capsys.readouterr().err
    assert "once: ended, but its caller's step after it failed: OSError: disk full" in err


def test_on_ray_too_a_run_is_retried_once_reported_and_not_run_again(tmp_path, local_ray):
    _check_retries_and_resume(tmp_path, "ray")


def test_a_ray_address_needs_the_ray_backend_and_no_ray_client():
    with pytest.raises(ValueError, match="needs --backend ray"):
        run_grid([], backend="serial", address="auto")
    from policies.grid import connect_ray

    with pytest.raises(ValueError, match="ray:// needs Ray Client"):
        connect_ray("ray://head:10001")


def test_table_scripts_default_to_ray_and_check_their_grid_flags(capsys):
    import argparse

    from policies.grid import add_grid_arguments

    parser = argparse.ArgumentParser(prog="table")
    add_grid_arguments(parser)
    assert parser.parse_args([]).backend == "ray"
    with pytest.raises(SystemExit):
        parser.parse_args(["--threads-per-run", "0"])
    assert "--threads-per-run: must be >= 1" in capsys.readouterr().err


def _ppo_grid(root):
    return [
        Task(
            f"seed{seed}",
            "policies.cli:run_command",
            {"argv": ["train", "--out", str(root / f"seed{seed}"), "--seed", str(seed), *TINY_PPO]},
            out=str(root / f"seed{seed}"),
        )  # fmt: skip
        for seed in (0, 1)
    ]


def _histories(root):
    import torch

    out = {}
    for seed in (0, 1):
        ckpt = torch.load(root / f"seed{seed}" / "checkpoint.pt", weights_only=False)
        out[seed] = [
            {k: v for k, v in row.items() if not k.startswith("time/") and "SPS" not in k}
            for row in ckpt["history"]
        ]
    return out


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def test_serial_and_local_ray_give_the_same_table(tmp_path, local_ray):
    serial = run_grid(_ppo_grid(tmp_path / "serial"), backend="serial", progress=False)
    on_ray = run_grid(_ppo_grid(tmp_path / "ray"), backend="ray", progress=False)
    assert all(o.ok for o in [*serial.values(), *on_ray.values()])
    a, b = _histories(tmp_path / "serial"), _histories(tmp_path / "ray")
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    assert a[0] != a[1]  # and the two seeds differ


def test_rollout_workers_split_the_copies_and_join_their_shares():
    from policies.checkpoint import build_policy
    from policies.rollout_workers import EPISODE_ID_STRIDE, RolloutWorker, join_rollouts
    from policies.train_config import make_config

    cfg = make_config("warehouse", "scalecomm", overrides=["num_envs=4", "rollout_steps=16",
                                                           "world.episode_steps=8"])  # fmt: skip
    weights = build_policy(cfg).state_dict()
    shares = [RolloutWorker(cfg, 2, 100 + 2 * w, w, w).collect(weights, 16) for w in range(2)]
    joined = join_rollouts(shares, wall_seconds=1.0)
    assert joined.actions.shape == (16, 4, 3) and joined.obs.shape[1] == 4
    assert joined.next_values.shape == (4, 3) and len(joined.episodes) == 8
    assert joined.sim_seconds + joined.inference_seconds == pytest.approx(1.0)
    np.testing.assert_array_equal(joined.actions[:, 2:], shares[1].actions)
    assert (joined.episode[:, 2:] >= EPISODE_ID_STRIDE).all()  # no two workers share an id
    assert (joined.episode[:, :2] < EPISODE_ID_STRIDE).all()


def test_training_with_rollout_workers_on_ray(tmp_path, local_ray):
    import torch

    from policies.cli import train_main

    out = tmp_path / "workers"
    argv = ["--out", str(out), *TINY_PPO, "--rollout-workers", "2"]
    assert train_main(argv) == 0
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ckpt["config"]["rollout_workers"] == 2 and len(ckpt["history"]) == 1
    assert (out / "policy.pt").is_file()


def test_a_ray_address_without_rollout_workers_is_one_error_line(tmp_path, capsys):
    from policies.cli import train_main

    argv = ["--out", str(tmp_path / "x"), *TINY_PPO, "--ray-address", "auto"]
    assert train_main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --ray-address needs --rollout-workers N (N >= 1)"]
    assert not (tmp_path / "x").exists()  # nothing written


def test_the_representation_table_is_the_same_serially_and_on_ray(tmp_path, local_ray):
    """scalecomm eval-repr's grid (one task per seed), tiny: the same records on either backend."""
    from policies.cli import eval_repr_main
    from policies.eval_repr import REFERENCES
    from tests.policies.ssl_synthetic import synthetic_buffer
    from tests.policies.test_ssl_smoke import TINY

    synthetic_buffer(episodes=3, steps=10).save(tmp_path / "train.npz")
    synthetic_buffer(episodes=3, steps=10, seed=1).save(tmp_path / "eval.npz")
    data = ["--set", "data.source=npz", "--set", f"data.path={tmp_path / 'train.npz'}",
            "--set", f"data.eval_path={tmp_path / 'eval.npz'}"]  # fmt: skip
    records = {}
    for backend in ("serial", "ray"):
        out = tmp_path / backend
        argv = ["--out", str(out), "--seeds", "0", "1", "--variants", "scalecomm", "simclr"]
        assert eval_repr_main([*argv, "--no-runs", "--backend", backend, *TINY, *data]) == 0
        rows = json.loads((out / "results.json").read_text())["records"]
        records[backend] = [{k: v for k, v in r.items() if "seconds" not in k} for r in rows]
    assert len(records["serial"]) == 2 * (2 + len(REFERENCES))  # seeds x (variants + controls)
    assert json.dumps(records["serial"], sort_keys=True) == json.dumps(
        records["ray"], sort_keys=True
    )


def test_a_retried_training_run_resumes_from_the_checkpoint_it_left(tmp_path):
    """A grid's training task that failed after saving a checkpoint is run again as written; it
    resumes (as written it would be refused: its --out holds a run already)."""
    import torch

    from policies.cli import run_command

    out = tmp_path / "run"
    argv = ["train", "--out", str(out), "--seed", "3", *TINY_PPO]
    assert run_command(argv) == 0
    again = [a if a != "1" or argv[i - 1] != "--iterations" else "2" for i, a in enumerate(argv)]
    assert run_command(again) == 0
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ckpt["iteration"] == 2 and len(ckpt["history"]) == 2
