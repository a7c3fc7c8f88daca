"""Sampler kinds against hand-computed windows, on a dataset whose values are row ids."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from manipagents.data.errors import DatasetError
from manipagents.data.replay import make_replay_buffer, select_episodes


class RowSource:
    """A dataset whose observation at row r is r and whose action is 10 r.

    Exposes just the attributes a replay buffer reads from a ``LeRobotSource``.
    """

    def __init__(self, lengths, *, dones_at=(), lazy_next=False):
        lengths = torch.tensor(lengths)
        self.root = "rows"
        self.episode_lengths = lengths
        self.episode_starts = torch.cumsum(lengths, 0) - lengths
        self.num_episodes = len(lengths)
        n = int(lengths.sum())
        self.num_frames = n
        episode = torch.repeat_interleave(torch.arange(len(lengths)), lengths)
        frame = torch.arange(n) - self.episode_starts[episode]
        last = frame == lengths[episode] - 1
        self.next_index = torch.where(last, torch.arange(n), torch.arange(n) + 1)
        obs = torch.arange(n, dtype=torch.float32).unsqueeze(-1)
        done = last.clone()
        done[list(dones_at)] = True
        nxt = {"reward": (torch.arange(n, dtype=torch.float32) + 1).unsqueeze(-1), "done": done.unsqueeze(-1)}
        if not lazy_next:
            nxt["observation"] = {"state": obs[self.next_index]}
        self.td = TensorDict(
            {
                "observation": {"state": obs},
                "action": obs * 10,
                "episode": episode,
                "frame_index": frame,
                "is_init": (frame == 0).unsqueeze(-1),
                "next": nxt,
            },
            batch_size=[n],
        )
        self.splits = {"train": list(range(1, len(lengths))), "valid": [0]}
        self.filter_keys = {"first_two": [0, 1], "empty": []}

    def as_tensordict(self):
        return self.td


def expected_window(source, anchor, before, after):
    """Rows of a window around ``anchor``, clamped to its episode, and the validity mask."""
    ep = int(source.td["episode"][anchor])
    first = int(source.episode_starts[ep])
    last = first + int(source.episode_lengths[ep]) - 1
    rows = [min(max(anchor + k, first), last) for k in range(-before, after)]
    mask = [first <= anchor + k <= last for k in range(-before, after)]
    return rows, mask


def test_step_batches_are_single_frames_with_next_observation():
    src = RowSource([5, 3, 4])
    batch = make_replay_buffer(src, "step", batch_size=64, seed=0).sample()
    assert batch.shape == (64,)
    rows = batch["observation", "state"].squeeze(-1).long()
    assert torch.equal(batch["action"].squeeze(-1), rows * 10.0)
    assert torch.equal(batch["next", "observation", "state"].squeeze(-1).long(), src.next_index[rows])


@pytest.mark.parametrize("frame_stack", [1, 3])
def test_sequence_windows_are_clamped_and_masked(frame_stack):
    src = RowSource([5, 3, 12])
    rb = make_replay_buffer(src, "sequence", batch_size=200, seq_len=4, frame_stack=frame_stack, seed=1)
    batch = rb.sample()
    assert batch.shape == (200, frame_stack - 1 + 4)
    obs = batch["observation", "state"].squeeze(-1).long()
    anchors = obs[:, frame_stack - 1]
    for i in range(200):
        rows, mask = expected_window(src, int(anchors[i]), frame_stack - 1, 4)
        assert obs[i].tolist() == rows
        assert batch["mask"][i].tolist() == mask
        assert batch["is_pad"][i].tolist() == [not m for m in mask]
    assert batch["is_init"][:, 0].all() and not batch["is_init"][:, 1:].any()
    # every frame of every episode is a possible anchor, short episodes included
    assert set(anchors.tolist()) == set(range(src.num_frames))


def test_subgoal_is_goal_horizon_ahead_clamped_to_episode_end():
    src = RowSource([5, 30])
    batch = make_replay_buffer(src, "subgoal", batch_size=300, seq_len=3, goal_horizon=4, seed=2).sample()
    anchors = batch["observation", "state"][:, 0].squeeze(-1).long()
    goal = batch["goal", "observation", "state"].squeeze(-1).long()
    ep_last = torch.where(anchors < 5, 4, 34)
    assert torch.equal(goal[:, 0], torch.minimum(anchors + 4, ep_last))
    assert (goal == goal[:, :1]).all(), "the goal is the same at every step of a window"


def test_n_step_transition_returns_stop_at_done_and_episode_end():
    gamma = 0.5
    src = RowSource([6, 4], dones_at=[2])
    batch = make_replay_buffer(src, "transition", batch_size=400, n_step=3, gamma=gamma, seed=3).sample()
    anchors = batch["observation", "state"].squeeze(-1).long()
    done = src.td["next", "done"].squeeze(-1)
    for i in range(400):
        t = int(anchors[i])
        last_row = int(src.episode_starts[src.td["episode"][t]] + src.episode_lengths[src.td["episode"][t]] - 1)
        ret, k, row = 0.0, 0, t
        while k < 3 and row <= last_row:
            ret += gamma**k * (row + 1)
            k += 1
            if done[row]:
                break
            row += 1
        final = t + k - 1
        assert batch["next", "reward"][i].item() == pytest.approx(ret)
        assert batch["next", "discount"][i].item() == pytest.approx(gamma**k)
        assert batch["next", "observation", "state"][i].item() == src.next_index[final].item()
        assert batch["next", "done"][i].item() == bool(done[final])


def test_lazy_next_observations_are_gathered_through_next_index():
    src = RowSource([4, 4], lazy_next=True)
    batch = make_replay_buffer(src, "transition", batch_size=50, seed=4).sample()
    rows = batch["observation", "state"].squeeze(-1).long()
    assert torch.equal(batch["next", "observation", "state"].squeeze(-1).long(), src.next_index[rows])


def test_split_and_filter_key_restrict_the_episodes():
    src = RowSource([5, 3, 4])
    assert select_episodes(src, split="train", filter_key="first_two") == [1]
    batch = make_replay_buffer(src, "step", batch_size=100, split="train", filter_key="first_two").sample()
    assert set(batch["episode"].tolist()) == {1}
    valid = make_replay_buffer(src, "sequence", batch_size=100, seq_len=2, split="valid").sample()
    assert set(valid["episode"].flatten().tolist()) == {0}


def test_seeded_buffers_repeat_their_batches():
    src = RowSource([5, 3, 4])
    a = make_replay_buffer(src, "sequence", batch_size=8, seq_len=3, seed=7)
    b = make_replay_buffer(src, "sequence", batch_size=8, seq_len=3, seed=7)
    for _ in range(3):
        assert torch.equal(a.sample()["observation", "state"], b.sample()["observation", "state"])


def test_keys_restrict_sampled_entries():
    src = RowSource([5, 3])
    batch = make_replay_buffer(src, "sequence", batch_size=4, seq_len=2, keys=[("observation", "state")]).sample()
    assert ("observation", "state") in batch.keys(True, True)
    assert "action" not in batch.keys()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"kind": "windows"}, "unknown sampler kind"),
        ({"kind": "sequence", "seq_len": 13}, "longer than every selected episode"),
        ({"kind": "step", "split": "test"}, "split 'test' does not exist"),
        ({"kind": "step", "filter_key": "empty"}, "no episode"),
        ({"kind": "step", "filter_key": "frist_two"}, "did you mean 'first_two'"),
        ({"kind": "step", "keys": [("observation", "sate")]}, "do not exist"),
    ],
)
def test_bad_requests_raise_dataset_errors(kwargs, message):
    src = RowSource([5, 12])
    kind = kwargs.pop("kind")
    with pytest.raises(DatasetError, match=message):
        make_replay_buffer(src, kind, batch_size=2, **kwargs)


@pytest.mark.parametrize("kind", ["step", "sequence", "transition"])
def test_a_storage_device_holds_a_copy_of_the_sampled_entries_and_samples_the_same(kind):
    # on a GPU the copy saves a host-to-device transfer per batch; on the CPU the same path
    # must sample the same batches from its own copy
    src = RowSource([5, 3, 12])
    keys = [("observation", "state"), "action"]
    plain = make_replay_buffer(src, kind, batch_size=32, seq_len=4, keys=keys, seed=3).sample()
    shared = make_replay_buffer(src, kind, batch_size=32, seq_len=4, keys=keys, seed=3)
    copied = make_replay_buffer(src, kind, batch_size=32, seq_len=4, keys=keys, seed=3, storage_device="cpu")
    src.td["action"].add_(1000.0)  # the copy does not see later changes of the dataset; the shared pages do
    batch = copied.sample()
    assert torch.equal(batch["action"], plain["action"]) and torch.equal(batch["observation", "state"], plain["observation", "state"])
    assert torch.equal(shared.sample()["action"], plain["action"] + 1000.0)
