"""Command-balanced sampling (TrainConfig.command_balance): the weights and the loader's draws."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.errors import InputError
from cordriver.model.config import FEATURES_TINY, TrainConfig
from cordriver.model.data import CorridorSource
from cordriver.training import PlannerDataModule
from cordriver.training.data import command_weights


def _slow_weights(command, beta):
    counts = {c: sum(1 for x in command if x == c) for c in set(command)}
    w = [counts[c] ** -beta for c in command]
    return np.array(w) / sum(w)


@settings(max_examples=50, deadline=None)
@given(command=st.lists(st.integers(0, 2), min_size=1, max_size=60), beta=st.floats(0.0, 1.0))
def test_command_weights_match_a_loop_and_share_by_count(command, beta):
    w = command_weights(np.array(command), beta)
    np.testing.assert_allclose(w, _slow_weights(command, beta), rtol=1e-12)
    assert abs(w.sum() - 1) < 1e-12
    present, counts = np.unique(command, return_counts=True)
    shares = np.array([w[np.array(command) == c].sum() for c in present])
    np.testing.assert_allclose(shares, counts ** (1 - beta) / (counts ** (1 - beta)).sum(), rtol=1e-9)


def test_command_weights_ends_and_errors():
    cmd = np.array([0] * 2 + [1] * 3 + [2] * 15)
    np.testing.assert_allclose(command_weights(cmd, 0.0), np.full(20, 1 / 20))  # plain shuffle
    w = command_weights(cmd, 1.0)
    np.testing.assert_allclose([w[cmd == c].sum() for c in range(3)], [1 / 3] * 3)
    with pytest.raises(InputError, match="balance"):
        command_weights(cmd, 1.5)
    with pytest.raises(InputError, match="command_balance"):
        TrainConfig(command_balance=-0.1)
    assert TrainConfig().command_balance == 0.0  # the default: VAD's plain shuffle
    stored = TrainConfig().to_dict()
    del stored["command_balance"]  # a config written by version 0.2 loads with the plain shuffle
    assert TrainConfig.from_dict(stored) == TrainConfig()


def test_balanced_loader_draws_the_commands_equally(tmp_path):
    """The training loader with command_balance 1 draws right / left / straight about equally often
    (a plain shuffle draws them in proportion), as many samples per epoch, seeded."""
    dm = PlannerDataModule(
        ["synthetic:6"],
        tmp_path / "cache",
        FEATURES_TINY,
        CorridorSource("none"),
        batch_size=8,
        val_fraction=0.0,
    )
    dm.prepare_data()
    dm.setup("fit")
    cmd = np.asarray(dm.train_set.arrays["command"])[dm.train_set.indices]
    counts = np.bincount(cmd, minlength=3)
    assert (counts > 0).all() and counts.max() > 3 * counts.min()  # unbalanced data

    def drawn(balance, epochs):
        dm.command_balance = balance
        out = []
        for _ in range(epochs):
            out += [int(c) for b in dm.train_dataloader() for c in b.command]
        return np.array(out)

    plain = drawn(0.0, 1)
    np.testing.assert_array_equal(np.sort(plain), np.sort(cmd))  # every sample once
    balanced = drawn(1.0, 40)
    assert len(balanced) == 40 * len(cmd)
    freq = np.bincount(balanced, minlength=3) / len(balanced)
    np.testing.assert_allclose(freq, [1 / 3] * 3, atol=0.03)
    np.testing.assert_array_equal(drawn(1.0, 1), drawn(1.0, 1))  # seeded: the same draws again
