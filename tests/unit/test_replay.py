"""Replay buffer: preallocation, wrap-around, terminated vs truncated, save/load."""

import numpy as np
import pytest
import torch

from agrl_ros.agents import td_target
from agrl_ros.replay import ReplayBuffer


def _fill(buf: ReplayBuffer, n: int) -> None:
    for i in range(n):
        s = np.full(buf.n_features, i, dtype=np.float32)
        buf.add(s, i % 3, float(i), s + 0.5, terminated=i % 4 == 3, truncated=i % 5 == 4)


def test_arrays_are_preallocated_and_written_in_place():
    buf = ReplayBuffer(8, 3)
    arrays = [buf.obs, buf.next_obs, buf.action, buf.reward, buf.terminated, buf.truncated]
    _fill(buf, 20)
    assert all(
        a is b
        for a, b in zip(
            arrays, [buf.obs, buf.next_obs, buf.action, buf.reward, buf.terminated, buf.truncated], strict=True
        )
    )
    assert buf.obs.shape == (8, 3) and buf.obs.dtype == np.float32


def test_wrap_around_overwrites_the_oldest():
    buf = ReplayBuffer(5, 2)
    _fill(buf, 7)
    assert len(buf) == 5 and buf.pos == 2
    # slots 0 and 1 now hold transitions 5 and 6; slots 2..4 still hold 2..4
    assert buf.reward.tolist() == [5.0, 6.0, 2.0, 3.0, 4.0]
    assert buf.obs[:, 0].tolist() == [5.0, 6.0, 2.0, 3.0, 4.0]
    assert np.allclose(buf.next_obs[:, 0], buf.obs[:, 0] + 0.5)
    assert buf.action.tolist() == [2, 0, 2, 0, 1]


def test_terminated_and_truncated_are_kept_apart():
    buf = ReplayBuffer(32, 2)
    _fill(buf, 20)
    i = np.arange(20)
    assert buf.terminated[:20].tolist() == (i % 4 == 3).tolist()
    assert buf.truncated[:20].tolist() == (i % 5 == 4).tolist()
    batch = buf.gather(np.array([3, 4, 19, 0]))
    assert batch.terminated.tolist() == [1.0, 0.0, 1.0, 0.0]


def test_truncation_bootstraps_termination_does_not():
    buf = ReplayBuffer(4, 1)
    buf.add(np.zeros(1, np.float32), 0, 1.0, np.ones(1, np.float32), terminated=True, truncated=False)
    buf.add(np.zeros(1, np.float32), 0, 1.0, np.ones(1, np.float32), terminated=False, truncated=True)

    class Const(torch.nn.Module):
        def forward(self, s):
            return torch.tensor([[2.0, 5.0]]).expand(s.shape[0], 2)

    y = td_target(Const(), Const(), buf.gather(np.array([0, 1])), gamma=0.5, double=False)
    assert y.tolist() == [1.0, 1.0 + 0.5 * 5.0]


def test_sample_is_seeded_and_only_from_filled_slots():
    a, b = ReplayBuffer(100, 2, seed=3), ReplayBuffer(100, 2, seed=3)
    _fill(a, 10)
    _fill(b, 10)
    sa, sb = a.sample(64), b.sample(64)
    assert np.array_equal(sa.index, sb.index) and sa.index.max() < 10
    with pytest.raises(ValueError):
        ReplayBuffer(4, 2).sample(1)


def test_save_load_round_trip(tmp_path):
    buf = ReplayBuffer(6, 3, seed=1)
    _fill(buf, 9)
    buf.sample(5)
    path = buf.save(tmp_path / "r.npz")
    back = ReplayBuffer.load(path)
    assert (back.pos, back.size, back.capacity) == (buf.pos, buf.size, buf.capacity)
    for name in ReplayBuffer.FIELDS:
        assert np.array_equal(getattr(back, name), getattr(buf, name))
    assert np.array_equal(back.sample(7).index, buf.sample(7).index)  # sampler state restored too
    with pytest.raises(ValueError):
        ReplayBuffer.load(path, capacity=7)
