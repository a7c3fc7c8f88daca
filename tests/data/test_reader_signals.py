"""Rewards, terminations, time-outs and success flags derived from whatever the data records."""

from __future__ import annotations

import numpy as np
import torch

from manipagents.data import LeRobotWriter, load_lerobot

LENGTHS = (4, 5, 3)
BASE = {
    "observation.state": {"dtype": "float32", "shape": (2,)},
    "action": {"dtype": "float32", "shape": (1,)},
}


def write(root, extra_features, columns):
    """Episodes whose state is the frame's row number, plus the given ``columns``
    (``name -> function(length) -> array``)."""
    writer = LeRobotWriter(root, fps=10, features={**BASE, **extra_features})
    row = 0
    for n in LENGTHS:
        ep = {
            "observation.state": np.repeat(np.arange(row, row + n, dtype=np.float32)[:, None], 2, axis=1),
            "action": np.zeros((n, 1), np.float32),
        }
        ep.update({name: make(n) for name, make in columns.items()})
        writer.add_episode(ep, task="t")
        row += n
    writer.finalize()


def last_frames():
    last = np.zeros(sum(LENGTHS), bool)
    last[np.cumsum(LENGTHS) - 1] = True
    return last


def test_without_rewards_or_dones_every_episode_end_is_a_timeout(tmp_path):
    write(tmp_path / "ds", {}, {})
    td = load_lerobot(tmp_path / "ds", cache_dir=tmp_path / "c").as_tensordict()
    last = last_frames()
    assert td["next", "reward"].shape == (12, 1) and not td["next", "reward"].any()
    assert not td["next", "terminated"].any()
    assert np.array_equal(td["next", "truncated"].numpy()[:, 0], last)
    assert np.array_equal(td["next", "done"].numpy()[:, 0], last)
    assert ("next", "success") not in td.keys(True, True)
    # the next state of row r is r + 1 within an episode, r itself at its last frame
    expected = np.where(last, np.arange(12), np.arange(12) + 1)
    assert np.array_equal(td["next", "observation", "state"].numpy()[:, 0], expected)


def test_recorded_terminations_timeouts_and_success(tmp_path):
    def terminated(n):  # only the first episode ends in a terminal state
        return (np.arange(n) == n - 1)[:, None] & (n == LENGTHS[0])

    def truncated(n):  # the last episode ends in a time-out
        return (np.arange(n) == n - 1)[:, None] & (n == LENGTHS[2])

    def success(n):
        return (np.arange(n) >= n - 2)[:, None]

    flag = {"dtype": "bool", "shape": (1,)}
    write(tmp_path / "ds", {"next.terminated": flag, "next.truncated": flag, "next.success": flag},
          {"next.terminated": terminated, "next.truncated": truncated, "next.success": success})
    td = load_lerobot(tmp_path / "ds", cache_dir=tmp_path / "c").as_tensordict()
    assert td["next", "terminated"][:, 0].nonzero().flatten().tolist() == [3]
    assert td["next", "truncated"][:, 0].nonzero().flatten().tolist() == [11]
    # done is set at every episode end, even where the data records neither
    assert td["next", "done"][:, 0].nonzero().flatten().tolist() == [3, 8, 11]
    assert td["next", "success"][:, 0].nonzero().flatten().tolist() == [2, 3, 7, 8, 10, 11]
    assert td["next", "success"].dtype == torch.bool and td["next", "success"].shape == (12, 1)
