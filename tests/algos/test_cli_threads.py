"""``capo-rl train --threads``: the run's torch intra-op threads, one by default (the benchmarks' setting)."""

from __future__ import annotations

import pytest
import torch

import capo_rl.algos.trainer as trainer
from capo_rl.algos.cli import TRAIN_THREADS, main


@pytest.mark.parametrize("argv, expected", [([], TRAIN_THREADS), (["--threads", "2"], 2)], ids=["default", "two"])
def test_train_runs_on_the_threads_it_is_given(argv, expected, monkeypatch, tmp_path):
    seen = {}

    def fake_train(cfg):
        seen["threads"] = torch.get_num_threads()
        return {}

    before = torch.get_num_threads()
    monkeypatch.setattr(trainer, "train", fake_train)
    try:
        assert main(["train", "--algo", "capo", "--env", "capo_rl/PendulumCost-v0", "--out", str(tmp_path / "r"),
                     *argv]) == 0
    finally:
        torch.set_num_threads(before)
    assert TRAIN_THREADS == 1 and seen["threads"] == expected
