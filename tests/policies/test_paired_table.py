"""The paired comparisons under the throughput table: each row against SCALE-COMM, the best
no-message row and the auction, world by world, with a verdict only where the interval says so."""

from __future__ import annotations

import numpy as np

from policies.evaluate_policy import paired_markdown, same_memory_baseline
from sim_world.stats import paired_difference


def _episodes(values):
    return [{"deliveries": float(v)} for v in values]


def _row(markdown: str, label: str) -> list[str]:
    line = next(x for x in markdown.splitlines() if x.startswith(f"| {label} |"))
    return [cell.strip() for cell in line.strip("|").split("|")]


def test_rows_are_paired_against_scalecomm_the_best_no_message_row_and_the_auction():
    worlds = np.arange(20.0)  # worlds differ a lot; the pairing must remove that
    reference = {"auction": _episodes(worlds + 10), "greedy": _episodes(worlds + 5)}
    noise = np.tile([0.1, -0.1], 10)
    learned = {
        "scalecomm": {"seeds": {"seed0": _episodes(worlds + 10 + noise)}},
        "nomsg": {"seeds": {"seed0": _episodes(worlds + 8)}},
        "dial": {"seeds": {"seed0": _episodes(worlds + 12 + noise)}},
    }
    text = paired_markdown(reference, learned)
    assert "the best no-message row is **nomsg**" in text
    assert "minus auction (95 % CI)" in text.splitlines()[2]
    label, mean, vs_scalecomm, vs_best, vs_auction, vs_same_memory = _row(
        text, "DIAL: SCALE-COMM init, receivers' gradient into the messages"
    )
    assert mean == "21.50"
    assert vs_scalecomm.startswith("+2.00 (") and "above" in vs_scalecomm
    assert vs_best.startswith("+4.00 (") and "above" in vs_best
    assert vs_auction.startswith("+2.00 (") and "above; +10.3%" in vs_auction
    assert vs_same_memory == "-"  # no `none` row to pair with
    # SCALE-COMM against the auction: +0.1 / -0.1 alternating, so the interval holds zero
    assert "tied" in _row(text, "SCALE-COMM (the paper's recipe)")[4]
    assert _row(text, "decentralised auction (explicit bids)")[4] == "-"
    assert "below" in _row(text, "greedy (nearest task)")[4]


def test_pairs_are_worlds_not_seed_copies_of_the_reference_rows():
    """Three seeds of one row must not triple the reference rows' worlds: the interval of
    auction minus greedy is that of its 20 worlds, and a one-seed row is still compared."""
    rng = np.random.default_rng(0)
    worlds = rng.normal(20.0, 3.0, 20)
    auction, greedy = worlds + rng.normal(1.0, 1.0, 20), worlds
    reference = {"auction": _episodes(auction), "greedy": _episodes(greedy)}
    seeds = {f"seed{s}": _episodes(worlds + 0.5 + s * 0.1) for s in range(3)}
    learned = {
        "scalecomm": {"seeds": seeds},
        "dial": {"seeds": {"seed0": _episodes(worlds + 2.0 + rng.normal(0, 0.5, 20))}},
    }
    text = paired_markdown(reference, learned)
    assert "20 held-out worlds" in text
    mean, low, high = paired_difference(greedy, auction)
    assert _row(text, "greedy (nearest task)")[4].startswith(
        f"{mean:+.2f} ({low:+.2f} .. {high:+.2f},"
    )
    # SCALE-COMM's figure on a world is its three seeds' mean: worlds + 0.6
    assert _row(text, "SCALE-COMM (the paper's recipe)")[1] == f"{np.mean(worlds) + 0.6:.2f}"
    mean, low, high = paired_difference(worlds + 0.6, auction)
    assert _row(text, "SCALE-COMM (the paper's recipe)")[4].startswith(
        f"{mean:+.2f} ({low:+.2f} .."
    )
    vs_scalecomm = _row(text, "DIAL: SCALE-COMM init, receivers' gradient into the messages")[2]
    assert vs_scalecomm != "-" and "above" in vs_scalecomm


def test_a_message_row_is_paired_with_the_no_message_row_of_its_own_memory():
    """A GRU message row's gain over the best no-message row mixes memory and messages; the
    last column pairs it with ``none-gru``, a feed-forward one with ``none``, and no-message
    or reference rows get none."""
    worlds = np.arange(20.0)
    noise = np.tile([0.1, -0.1], 10)
    reference = {"auction": _episodes(worlds + 10)}
    learned = {
        "none": {"seeds": {"seed0": _episodes(worlds + 12)}},
        "none-gru": {"seeds": {"seed0": _episodes(worlds + 9 + noise)}},
        "scalecomm": {"seeds": {"seed0": _episodes(worlds + 11 + noise)}},
        "scalecomm-gru": {"seeds": {"seed0": _episodes(worlds + 10)}},
    }
    text = paired_markdown(reference, learned)
    assert "minus no messages, same memory (95 % CI)" in text.splitlines()[2]
    gru = _row(text, "SCALE-COMM, GRU")
    assert gru[3].startswith("-2.00 (") and "below" in gru[3]  # against the best, `none`
    assert gru[5].startswith("+1.00 (") and "above" in gru[5]  # against `none-gru`
    feed_forward = _row(text, "SCALE-COMM (the paper's recipe)")
    assert feed_forward[5].startswith("-1.00 (") and "below" in feed_forward[5]
    for label in (
        "no messages, GRU",
        "no messages (method none)",
        "decentralised auction (explicit bids)",
    ):
        assert _row(text, label)[5] == "-", label


def test_the_same_memory_baseline_follows_the_rows_flags():
    assert same_memory_baseline("dial-gru") == "none-gru"
    assert same_memory_baseline("cacl") == "none"
    assert same_memory_baseline("none-gru") is None
    assert same_memory_baseline("masked") is None
    assert same_memory_baseline("auction") is None
