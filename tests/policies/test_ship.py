"""``scalecomm ship``: the table's best run is chosen on the table's worlds, tested against the
shipped file on fresh ones, and replaces it only when the paired interval is above zero."""

from __future__ import annotations

import json
import shutil

import pytest

from policies.cli import ship_main
from policies.export import DEFAULT_POLICY_DIR
from policies.runtime import export_untrained_policy
from policies.ship import REPO, TEST_SEED, best_candidate, portable
from sim_world.config import world_config

TRAINED = DEFAULT_POLICY_DIR / "scalecomm_small.pt"
WORLD = ["--scenario", "decentralised", "--layout", "small", "--steps", "150"]


def _table(runs, rows):
    """A table.json as scalecomm eval writes it, with a policy file in each listed run."""
    for key, seeds in rows.items():
        for seed, source in seeds.items():
            (runs / key / seed).mkdir(parents=True)
            shutil.copyfile(source[1], runs / key / seed / "policy.pt")
    table = [
        {"key": key, "learned": True, "mean": sum(v[0] for v in seeds.values()) / len(seeds),
         "seed_means": {seed: v[0] for seed, v in seeds.items()}}
        for key, seeds in rows.items()
    ]  # fmt: skip
    table.append({"key": "auction", "mean": 99.0})  # a reference row is never a candidate
    (runs / "table.json").write_text(json.dumps({"command": "test", "rows": table}))


@pytest.fixture
def untrained(tmp_path):
    return export_untrained_policy(
        tmp_path / "untrained.pt", world_config("decentralised", "small"), seed=1
    )


def test_the_best_row_and_its_best_seed_are_the_candidate(tmp_path, untrained):
    runs = tmp_path / "runs"
    _table(runs, {"none": {"seed0": (20.0, untrained)},
                  "dial-gru": {"seed0": (21.0, untrained), "seed1": (23.0, TRAINED)}})  # fmt: skip
    best = best_candidate(runs)
    assert (best.row, best.seed, best.row_mean, best.seed_mean) == ("dial-gru", "seed1", 22.0, 23.0)
    assert best.path == str(runs / "dial-gru" / "seed1" / "policy.pt")


def test_a_table_of_records_ships_from_the_runs_root_that_has_the_policy_files(tmp_path, untrained):
    """results/tables_*: the table of every seed, no policy file (records keep none); the
    policy comes from --policies, and a better seed trained on another machine is named."""
    runs, records = tmp_path / "runs", tmp_path / "results"
    _table(runs, {"dial-gru": {"seed0": (21.0, untrained)}, "none": {"seed0": (1.0, untrained)}})
    _table(records, {"dial-gru": {"seed0": (21.0, untrained), "seed1": (25.0, TRAINED)},
                     "none": {"seed0": (1.0, untrained)}})  # fmt: skip
    for policy in records.rglob("policy.pt"):
        policy.unlink()
    with pytest.raises(ValueError, match="pass --policies with the runs root"):
        best_candidate(records)
    best = best_candidate(records, [runs])
    assert (best.row, best.seed, best.row_mean) == ("dial-gru", "seed0", 23.0)
    assert best.path == str(runs / "dial-gru" / "seed0" / "policy.pt")
    assert best.passed_over == ("seed1",)


def test_a_better_candidate_is_shipped_with_its_copies_and_a_worse_one_is_not(
    tmp_path, untrained, capsys
):
    runs = tmp_path / "runs"
    _table(runs, {"scalecomm": {"seed0": (20.0, TRAINED)}})
    shipped = tmp_path / "ship" / "scalecomm_small.pt"
    shipped.parent.mkdir()
    shutil.copyfile(untrained, shipped)
    shipped.with_name(shipped.name + ".onnx").write_bytes(b"a stale copy")
    argv = ["--runs", str(runs), *WORLD, "--shipped", str(shipped), "--episodes", "6"]
    assert ship_main(argv) == 0  # without --write nothing changes
    assert "ship: scalecomm/seed0" in capsys.readouterr().out
    assert shipped.read_bytes() == untrained.read_bytes()
    assert ship_main([*argv, "--write"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("ship: ") and out.strip().endswith("written")
    assert shipped.read_bytes() == TRAINED.read_bytes()
    assert shipped.with_name(shipped.name + ".onnx").read_bytes() != b"a stale copy"
    verdict = json.loads((runs / "ship.json").read_text())
    assert verdict["written"] and verdict["first_seed"] == TEST_SEED and verdict["low"] > 0
    assert verdict["shipped"] == str(shipped.resolve())  # outside the repository: absolute
    # against the repository's own shipped file (no --write: it is only read)
    assert ship_main(["--runs", str(runs), *WORLD, "--episodes", "2"]) == 0
    capsys.readouterr()
    assert json.loads((runs / "ship.json").read_text())["shipped"] == str(TRAINED.relative_to(REPO))
    assert verdict["candidate"]["path"] == str(
        (runs / "scalecomm" / "seed0" / "policy.pt").resolve()
    )
    # the same file against itself: no gain, kept
    assert ship_main([*argv, "--write"]) == 0
    assert capsys.readouterr().out.startswith("keep: ")
    assert shipped.read_bytes() == TRAINED.read_bytes()


def test_the_verdict_names_the_repositorys_files_relative_to_it(tmp_path):
    """ship.json is committed (results/tables_*): a shipped file of the repository is named
    as another clone finds it; a file outside (another machine's runs root) as given."""
    assert portable(TRAINED) == "policies/default_policy/scalecomm_small.pt"
    assert portable(REPO / "results" / ".." / "README.md") == "README.md"
    assert portable(tmp_path / "seed1" / "policy.pt") == str(tmp_path / "seed1" / "policy.pt")


@pytest.mark.parametrize(
    "setup, message",
    [("no table", "table.json not found"), ("no learned row", "no learned row"),
     ("no file", "has no policy file of any seed")],
)  # fmt: skip
def test_bad_input_is_one_line_and_changes_nothing(tmp_path, capsys, setup, message):
    runs = tmp_path / "runs"
    runs.mkdir()
    if setup == "no learned row":
        (runs / "table.json").write_text(json.dumps({"rows": [{"key": "auction", "mean": 1}]}))
    if setup == "no file":
        row = {"key": "none", "learned": True, "mean": 1.0, "seed_means": {"seed0": 1.0}}
        (runs / "table.json").write_text(json.dumps({"rows": [row]}))
    before = TRAINED.read_bytes()
    assert ship_main(["--runs", str(runs), *WORLD, "--write"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err
    assert TRAINED.read_bytes() == before
    assert not (runs / "ship.json").exists()


def test_the_warehouse_world_seeds_of_every_use_are_disjoint_for_a_hundred_training_seeds():
    """The ship test's worlds, the table's held-out worlds, scalecomm ssl's data, each seed's
    Phase I collection and its training copies: no world seed is used by two of them (a
    warehouse episode's world is its seed, so an overlap replays a held-out world)."""
    from policies.data import DataConfig
    from policies.evaluate_policy import EVAL_SEED
    from policies.train_config import (
        PRETRAIN_SEED_STRIDE,
        TRAIN_SEED_STRIDE,
        make_config,
        pretrain_seed,
    )

    cfg = make_config("warehouse", "scalecomm")
    ssl = DataConfig()
    # Phase I: copies x the episodes each copy starts in its steps (one more when one ends)
    per_copy = cfg.pretrain.steps // cfg.world.episode_steps + 1
    assert cfg.pretrain.copies * per_copy <= PRETRAIN_SEED_STRIDE
    run_steps = 200 * cfg.num_envs * cfg.rollout_steps  # a run of 200 iterations: 3 x the table's
    assert run_steps <= TRAIN_SEED_STRIDE
    ranges = {
        "ssl data": (ssl.seed, ssl.seed + ssl.episodes),
        "ssl held-out": (ssl.eval_seed, ssl.eval_seed + ssl.eval_episodes),
        "table held-out (up to 10,000 worlds)": (EVAL_SEED, EVAL_SEED + 10_000),
        "ship test (up to 10,000 worlds)": (TEST_SEED, TEST_SEED + 10_000),
    }
    for seed in range(100):
        ranges[f"phase I {seed}"] = (
            pretrain_seed(seed),
            pretrain_seed(seed) + PRETRAIN_SEED_STRIDE,
        )
        first = (seed + 1) * TRAIN_SEED_STRIDE
        ranges[f"training {seed}"] = (first, first + run_steps)
    spans = sorted((low, high, name) for name, (low, high) in ranges.items())
    for (_, high, name), (low, _, after) in zip(spans, spans[1:], strict=False):
        assert high <= low, f"{name} overlaps {after}"
