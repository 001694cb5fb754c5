"""The TorchScript policy file of any method, with or without memory: same outputs as the eager
policy, metadata, the wire, and refusals."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from policies.export import (
    DEFAULT_POLICY,
    PolicyFileError,
    PolicyLayoutError,
    export_policy,
    load_policy,
)
from policies.methods import METHODS
from sim_world import Warehouse, WarehouseConfig
from tests.policies.nets import LAYOUT, make_policy, step, warehouse_batch


def _exported_step(policy, module, obs, peers, mask, agent, state):
    """The eager policy's one step as the file computes it (peers read as the wire gives them)."""
    logits, _, sent, new_state = step(policy, obs, peers, mask, agent, state)
    file_out = module(obs, agent, peers, mask, state)
    return (logits, sent, new_state), file_out


@pytest.mark.parametrize("memory", ["none", "lstm"])
@pytest.mark.parametrize("method", METHODS)
def test_exported_module_equals_the_eager_policy_in_every_edge_case(tmp_path, method, memory):
    policy = make_policy(method, memory)
    path = export_policy(policy, tmp_path / "p.pt", command="pytest")
    loaded = load_policy(path, LAYOUT)
    module = loaded.module
    d, S = policy.message_dim, policy.state_dim
    cases = []
    obs, peers, mask = warehouse_batch(b=32, p=2, d=d)
    agent = torch.arange(32) % 3
    cases.append((obs, peers, mask, agent, torch.rand(32, S)))  # a batch of 32
    cases.append((obs[:1], peers[:1], mask[:1], agent[:1], torch.zeros(1, S)))  # a batch of one
    none = torch.zeros(4, 0, d), torch.zeros(4, 0, dtype=torch.bool)  # no peers at all
    cases.append((obs[:4], *none, agent[:4], torch.zeros(4, S)))
    masked = torch.zeros(4, 2, dtype=torch.bool)  # every peer masked
    cases.append((obs[:4], peers[:4], masked, agent[:4], torch.zeros(4, S)))
    empty = obs[:4].clone()
    empty[:, LAYOUT.offsets[0] : LAYOUT.offsets[2]] = 0.0  # every task slot empty
    cases.append((empty, peers[:4], mask[:4], agent[:4], torch.zeros(4, S)))
    with torch.no_grad():
        for o, p, m, a, s in cases:
            (logits, sent, state), (f_logits, f_msg, f_symbol, f_state) = _exported_step(
                policy, module, o, p, m, a, s
            )
            torch.testing.assert_close(f_logits, logits, atol=1e-5, rtol=0, equal_nan=True)
            torch.testing.assert_close(f_msg, sent, atol=1e-6, rtol=0)
            torch.testing.assert_close(f_state, state, atol=1e-6, rtol=0)
            assert torch.equal(f_logits.argmax(-1), logits.argmax(-1))
            assert torch.isfinite(f_logits[:, -1]).all()  # skip is always possible
            if loaded.wire == "none":
                assert (f_symbol == -1).all()
            elif loaded.wire == "bits":
                weights = 2 ** torch.arange(d)
                assert torch.equal(f_symbol, (f_msg.long() * weights).sum(-1))
    meta = loaded.metadata
    assert not {"num_candidates", "scan_bins", "n_self", "layout_version"} & set(meta)
    assert meta["method"] == method and meta["memory"] == memory and meta["state_dim"] == S
    assert meta["memory_steps"] == ("decisions" if S else "every step")
    assert meta["wire"] == policy.wire and meta["per_agent"] == (len(policy.nets) > 1)
    assert meta["training_command"] == "pytest" and meta["git_revision"]
    assert loaded.layout == LAYOUT


def test_layout_mismatch_is_refused_naming_the_difference(tmp_path):
    path = export_policy(make_policy(), tmp_path / "p.pt")
    other = dataclasses.replace(LAYOUT, age_scale=LAYOUT.age_scale * 2)
    with pytest.raises(PolicyLayoutError, match="age_scale"):
        load_policy(path, other)
    with pytest.raises(PolicyLayoutError, match="version"):
        load_policy(path, dict(LAYOUT.to_dict(), version="scalecomm-obs/0"))


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_missing_and_corrupt_files_are_refused_with_one_line(tmp_path):
    with pytest.raises(PolicyFileError, match="no such policy file"):
        load_policy(tmp_path / "absent.pt", LAYOUT)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a zip archive at all")
    with pytest.raises(PolicyFileError, match="not a readable TorchScript") as err:
        load_policy(junk, LAYOUT)
    assert "\n" not in str(err.value)
    good = export_policy(make_policy(), tmp_path / "p.pt").read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good[: len(good) // 2])
    with pytest.raises(PolicyFileError):
        load_policy(truncated, LAYOUT)
    bare = tmp_path / "bare.pt"
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), str(bare))
    with pytest.raises(PolicyFileError, match="metadata"):
        load_policy(bare, LAYOUT)


@pytest.mark.parametrize("layout_name", ["small", "medium", "large"])
def test_each_shipped_policy_fits_its_layout_of_the_default_world_and_is_small(layout_name):
    world = Warehouse(WarehouseConfig(layout=layout_name)).obs_layout
    path = DEFAULT_POLICY.parent / f"scalecomm_{layout_name}.pt"
    policy = load_policy(path, world)
    assert path.stat().st_size < 2 * 1024 * 1024
    assert f"--layout {layout_name}" in policy.metadata["training_command"]
    assert policy.metadata["method"] == "scalecomm" and policy.wire == "unit"
    obs = torch.rand(1, world.flat_size)
    logits, message, _, _ = policy.module(
        obs, torch.zeros(1, dtype=torch.long), torch.zeros(1, 0, 32),
        torch.zeros(1, 0, dtype=torch.bool), torch.zeros(1, 0),
    )  # fmt: skip
    assert logits.shape == (1, world.num_actions)
    assert torch.allclose(message.norm(), torch.tensor(1.0), atol=1e-5)


def test_the_default_policy_is_the_default_worlds():
    load_policy(None, Warehouse(WarehouseConfig()).obs_layout)  # raises if it does not fit
    assert DEFAULT_POLICY.name == "scalecomm_small.pt"


def test_a_policy_of_the_shared_queue_layout_is_refused_on_the_decentralised_world(tmp_path):
    from policies.runtime import export_untrained_policy
    from sim_world.config import load_scenario

    path = export_untrained_policy(tmp_path / "v1.pt", load_scenario("shared-queue"))
    with pytest.raises(PolicyLayoutError) as err:
        load_policy(path, Warehouse(load_scenario("decentralised")).obs_layout)
    message = str(err.value)
    assert "\n" not in message and "scalecomm-obs/1" in message and "scalecomm-obs/2" in message


def test_export_untrained_writes_a_policy_for_a_layout_nobody_trained(tmp_path, capsys):
    """scalecomm export --untrained --layout L [--method M --memory gru]: a file of that layout
    (loads against it, refused on another) whose metadata says it is untrained; with --ckpt
    the world flags are refused."""
    from policies.cli import export_main

    out = tmp_path / "untrained_medium.pt"
    argv = ["--untrained", "--layout", "medium", "--method", "aecomm", "--memory", "gru"]
    assert export_main([*argv, "--out", str(out)]) == 0
    medium = Warehouse(WarehouseConfig(layout="medium")).obs_layout
    policy = load_policy(out, medium)
    assert "untrained" in policy.metadata["training_command"]
    assert policy.metadata["method"] == "aecomm" and policy.recurrent and policy.wire == "bits"
    with pytest.raises(PolicyLayoutError):
        load_policy(out, LAYOUT)
    assert export_main(["--untrained", "--out", str(out)]) == 2  # exists: not overwritten
    capsys.readouterr()
    argv = ["--ckpt", "x.pt", "--layout", "medium", "--out", str(tmp_path / "y.pt")]
    assert export_main(argv) == 2
    err = capsys.readouterr().err
    assert "apply to --untrained only" in err and err.count("\n") == 1
