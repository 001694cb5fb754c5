"""``scalecomm eval`` runs at the torch thread count it is given (one by default): two
evaluations at torch's default of one thread per core, sharing two cores, ran 40x slower."""

from __future__ import annotations

import torch

from policies.cli import eval_main
from policies.export import DEFAULT_POLICY


def test_eval_sets_the_torch_threads_it_is_given(capsys):
    before = torch.get_num_threads()
    try:
        for threads in (2, 1):
            argv = ["--policy", str(DEFAULT_POLICY), "--episodes", "1", "--steps", "5",
                    "--threads", str(threads)]  # fmt: skip
            assert eval_main(argv) == 0
            assert torch.get_num_threads() == threads
        assert "deliveries" in capsys.readouterr().out
    finally:
        torch.set_num_threads(before)
