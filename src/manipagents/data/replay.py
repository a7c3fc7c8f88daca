"""Replay buffers over LeRobot datasets that sample what each algorithm needs.

A buffer is a plain `torchrl.data.TensorDictReplayBuffer` made of two parts:

* `EpisodeSampler` draws *anchor* frames `t` uniformly among the frames of the
  selected episodes (a split and/or a filter key);
* `EpisodeStorage` (a `TensorStorage` over the dataset's
  memory-mapped TensorDict) turns each anchor into the sample an algorithm consumes, in
  one vectorised gather: a frame, a window `t - frame_stack + 1 .. t + seq_len - 1`
  clamped to the episode and padded by repeating the edge frame (robomimic's
  `SequenceDataset` convention, also LeRobot's `delta_timestamps` one), a subgoal
  `goal_horizon` steps ahead, or an n-step transition.

`batch_size` always counts samples: `batch_size=100, kind="sequence"` gives 100
windows of `seq_len` steps, a `[100, seq_len]` TensorDict (robomimic's meaning, not
the number of frames as in TorchRL's `SliceSampler`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.samplers import Sampler

from .errors import DatasetError, suggest
from .keys import NestedKey, key_tuple

__all__ = ["make_replay_buffer", "EpisodeSampler", "EpisodeStorage", "SampleSpec", "SampleKind"]

SampleKind = Literal["step", "transition", "sequence", "subgoal"]
_KINDS = ("step", "transition", "sequence", "subgoal")


@dataclass(frozen=True)
class SampleSpec:
    """What one sample is, relative to its anchor frame `t`.

    Attributes:
        kind: `"step"` (the frame), `"transition"` (`(s, a, r, s', done)`, optionally
            n-step), `"sequence"` (a window) or `"subgoal"` (a window plus the
            observation `goal_horizon` steps after `t` under `("goal", "observation")`).
        seq_len: window length after the anchor (the anchor included).
        frame_stack: number of frames of history up to and including the anchor; the
            window then holds `frame_stack - 1 + seq_len` steps.
        goal_horizon: subgoal distance H (`kind="subgoal"`), clamped to the episode end.
        n_step: transition horizon n; the reward becomes `sum_k gamma^k r_{t+k}` up to the
            first done or the episode end, `("next", "observation")` the observation after
            the last included step and `("next", "discount")` holds `gamma^k` for the k
            steps included (only written when `n_step > 1`).
        gamma: discount of the n-step return.
    """

    kind: SampleKind = "step"
    seq_len: int = 1
    frame_stack: int = 1
    goal_horizon: int = 10
    n_step: int = 1
    gamma: float = 0.99

    @property
    def window(self) -> int:
        """Number of frames gathered per sample (1 for single steps)."""
        if self.kind in ("sequence", "subgoal"):
            return self.frame_stack - 1 + self.seq_len
        if self.kind == "transition":
            return self.n_step
        return 1


class EpisodeSampler(Sampler):
    """Uniform sampler over the frames of a fixed set of episodes.

    Every frame of the selected episodes is an equally likely anchor (robomimic samples
    windows the same way, with `pad_seq_length=True`).

    Args:
        episode_starts: first storage row of every episode of the dataset.
        episode_lengths: number of frames of every episode.
        episodes: positions of the episodes to sample from.
        generator: optional `torch.Generator` for reproducible sampling.
    """

    def __init__(
        self,
        episode_starts: torch.Tensor,
        episode_lengths: torch.Tensor,
        episodes: Sequence[int],
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        episodes = torch.as_tensor(list(episodes), dtype=torch.long)
        starts, lengths = episode_starts[episodes], episode_lengths[episodes]
        self.episodes = episodes
        self.rows = torch.repeat_interleave(starts, lengths) + _ranges(lengths)
        self.generator = generator

    def sample(self, storage: Any, batch_size: int) -> tuple[torch.Tensor, dict]:
        pick = torch.randint(len(self.rows), (batch_size,), generator=self.generator)
        return self.rows[pick], {}

    def __len__(self) -> int:
        return len(self.rows)

    # The set of rows is fixed at construction; nothing is written at run time.
    def _empty(self) -> None:
        pass

    def dumps(self, path: Any) -> None:
        pass

    def loads(self, path: Any) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        pass


class EpisodeStorage(TensorStorage):
    """A read-only storage that turns anchor frames into windows, subgoals or transitions.

    Args:
        data: the dataset as a flat `[num_frames]` TensorDict (e.g. memory-mapped).
        episode_starts / episode_lengths: episode bounds in rows of `data`.
        spec: the `SampleSpec` each anchor is expanded to.
        next_index: optional `[num_frames]` row of the next frame within the episode
            (the frame itself at an episode's end), used to gather next observations
            that `data` does not hold under `("next", "observation")` (e.g. images).
    """

    def __init__(
        self,
        data: TensorDictBase,
        episode_starts: torch.Tensor,
        episode_lengths: torch.Tensor,
        spec: SampleSpec,
        next_index: torch.Tensor | None = None,
    ) -> None:
        # plain tensors over the same (memory-mapped) storage index faster than
        # MemoryMappedTensor views, and share the pages: no copy is made
        data = data.apply(lambda t: t.as_subclass(torch.Tensor))
        super().__init__(data, max_size=data.shape[0])
        self.spec = spec
        episode_of_row = torch.repeat_interleave(
            torch.arange(len(episode_starts)), episode_lengths
        )
        self.first_row = episode_starts[episode_of_row]
        self.last_row = (episode_starts + episode_lengths - 1)[episode_of_row]
        offsets = torch.arange(spec.window) - (spec.frame_stack - 1 if spec.window > 1 else 0)
        if spec.kind == "transition":
            offsets = torch.arange(spec.n_step)
        self.offsets = offsets
        obs = data.get("observation", None)
        next_obs = data.get(("next", "observation"), None)
        self.lazy_next_keys = [
            key
            for key in (obs.keys(True, True) if obs is not None else ())
            if next_obs is None or key not in next_obs.keys(True, True)
        ]
        if self.lazy_next_keys and next_index is None:
            raise DatasetError(
                f"observations {self.lazy_next_keys} have no ('next', 'observation') "
                "entry and no next_index was given to build them"
            )
        self.next_index = next_index

    def get(self, index: Any) -> TensorDictBase:
        anchors = torch.as_tensor(index, dtype=torch.long)
        spec = self.spec
        data = self._storage
        if spec.kind == "step":
            return self._with_next(data[anchors], anchors)
        rows = anchors.unsqueeze(-1) + self.offsets
        first, last = self.first_row[anchors].unsqueeze(-1), self.last_row[anchors].unsqueeze(-1)
        clamped = torch.minimum(torch.maximum(rows, first), last)
        if spec.kind == "transition":
            return self._n_step(data, anchors, clamped, rows <= last)
        out = data[clamped]
        mask = rows == clamped
        out.set("mask", mask)
        out.set("is_pad", ~mask)
        out.set("is_init", (self.offsets == self.offsets[0]).expand_as(mask).unsqueeze(-1).clone())
        if spec.kind == "subgoal":
            goal_rows = torch.minimum(anchors + spec.goal_horizon, last.squeeze(-1))
            goal = TensorDict({"observation": data.get("observation")[goal_rows]}, batch_size=goal_rows.shape)
            # the same goal at every step of the window
            out.set("goal", goal.unsqueeze(-1).expand(out.shape))
        return out

    def _with_next(self, out: TensorDictBase, rows: torch.Tensor) -> TensorDictBase:
        if self.lazy_next_keys:
            nxt = self._storage.get("observation")[self.next_index[rows]]
            for key in self.lazy_next_keys:
                out.set(("next", "observation") + key_tuple(key), nxt.get(key))
        return out

    def _n_step(
        self, data: TensorDictBase, anchors: torch.Tensor, rows: torch.Tensor, in_episode: torch.Tensor
    ) -> TensorDictBase:
        out = self._with_next(data[anchors], anchors)
        if self.spec.n_step == 1:
            return out
        window = data.select(("next", "reward"), ("next", "done"))[rows]
        done = window.get(("next", "done")).squeeze(-1)
        # a step counts if it is in the episode and no done happened strictly before it
        done_before = torch.cumsum(done.long(), dim=-1) - done.long()
        included = in_episode & (done_before == 0)
        k = included.sum(-1)
        discounts = self.spec.gamma ** torch.arange(self.spec.n_step, dtype=torch.float32)
        reward = (window.get(("next", "reward")).squeeze(-1) * discounts * included).sum(-1)
        last_rows = rows.gather(-1, (k - 1).unsqueeze(-1)).squeeze(-1)
        last = self._with_next(data[last_rows], last_rows)
        out.set("next", last.get("next").clone())
        out.set(("next", "reward"), reward.unsqueeze(-1))
        out.set(("next", "discount"), (self.spec.gamma**k).to(torch.float32).unsqueeze(-1))
        out.set(("next", "n_steps"), k.unsqueeze(-1))
        return out

    def set(self, *args: Any, **kwargs: Any) -> None:
        raise RuntimeError("EpisodeStorage is read-only: it serves a dataset on disk")


def make_replay_buffer(
    source: Any,
    kind: SampleKind = "step",
    *,
    batch_size: int,
    seq_len: int = 10,
    frame_stack: int = 1,
    goal_horizon: int = 10,
    n_step: int = 1,
    gamma: float = 0.99,
    split: str | None = None,
    filter_key: str | None = None,
    keys: Sequence[NestedKey] | None = None,
    device: torch.device | str | None = None,
    storage_device: torch.device | str | None = None,
    seed: int | None = None,
    prefetch: int | None = None,
) -> TensorDictReplayBuffer:
    """Build a TorchRL replay buffer that samples `kind` batches from `source`.

    Args:
        source: a [`LeRobotSource`][manipagents.data.LeRobotSource] (from `load_lerobot`).
        kind: `"step"` → `[B]` frames (BC, BC-GMM); `"transition"` → `[B]`
            `(s, a, r, s', done)` with optional n-step returns (BCQ, CQL);
            `"sequence"` → `[B, frame_stack - 1 + seq_len]` windows padded by
            repeating the edge frame, with `"mask"` (True on real steps), `"is_pad"`
            and `"is_init"` (window starts) (BC-RNN); `"subgoal"` → sequences plus
            `("goal", "observation", ...)`, the observation `goal_horizon` steps after
            the anchor clamped to the episode's last frame (HBC, IRIS).
        batch_size: number of samples (windows for sequence kinds) per batch.
        seq_len / frame_stack / goal_horizon / n_step / gamma: see `SampleSpec`.
        split: `"train"`, `"valid"` or None (all episodes).
        filter_key: a named subset of episodes (`source.filter_keys`).
        keys: restrict the sampled entries to these keys (faster); the bookkeeping keys
            the sampler needs are always kept.
        device: move batches to this device (pinned, non-blocking copies on CUDA).
        storage_device: copy the sampled entries (`keys` and the bookkeeping entries) to
            this device once, so that batches are gathered there: on a GPU, no
            host-to-device copy of every batch (None: sample the memory-mapped dataset).
        seed: seed of the sampler's generator (None: torch's global RNG).
        prefetch: number of batches to prepare in background threads.
    """
    if kind not in _KINDS:
        raise DatasetError(f"unknown sampler kind {kind!r}: expected one of {_KINDS}{suggest(kind, _KINDS)}")
    if seq_len < 1 or frame_stack < 1 or n_step < 1 or goal_horizon < 0:
        raise DatasetError(
            f"seq_len, frame_stack and n_step must be >= 1 and goal_horizon >= 0, got "
            f"seq_len={seq_len}, frame_stack={frame_stack}, n_step={n_step}, goal_horizon={goal_horizon}"
        )
    episodes = select_episodes(source, split=split, filter_key=filter_key)
    lengths = source.episode_lengths
    if kind in ("sequence", "subgoal") and seq_len > int(lengths[episodes].max()):
        raise DatasetError(
            f"seq_len={seq_len} is longer than every selected episode of {source.root} "
            f"(longest: {int(lengths[episodes].max())} frames)"
        )
    data = source.as_tensordict()
    if keys is not None:
        data = _select(data, keys)
    if storage_device is not None:
        data = data.apply(lambda t: t.as_subclass(torch.Tensor).to(storage_device, copy=True))
    spec = SampleSpec(
        kind=kind,
        seq_len=seq_len if kind in ("sequence", "subgoal") else 1,
        frame_stack=frame_stack if kind in ("sequence", "subgoal") else 1,
        goal_horizon=goal_horizon,
        n_step=n_step,
        gamma=gamma,
    )
    storage = EpisodeStorage(
        data, source.episode_starts, lengths, spec, next_index=getattr(source, "next_index", None)
    )
    generator = None
    if seed is not None:
        generator = torch.Generator().manual_seed(seed)
    sampler = EpisodeSampler(source.episode_starts, lengths, episodes, generator=generator)
    device = torch.device(device) if device is not None else None
    buffer = TensorDictReplayBuffer(
        storage=storage,
        sampler=sampler,
        batch_size=batch_size,
        prefetch=prefetch,
        pin_memory=device is not None and device.type == "cuda",
    )
    if device is not None and device.type != "cpu":
        buffer.append_transform(lambda td: td.to(device, non_blocking=True))
    return buffer


def select_episodes(source: Any, *, split: str | None = None, filter_key: str | None = None) -> list[int]:
    """Positions of the episodes in `split` ∩ `filter_key` (all episodes for None)."""
    chosen = set(range(source.num_episodes))
    for name, groups, what in ((split, source.splits, "split"), (filter_key, source.filter_keys, "filter key")):
        if name is None:
            continue
        if name not in groups:
            raise DatasetError(
                f"{what} {name!r} does not exist in {source.root}: available {sorted(groups)}"
                f"{suggest(name, groups)}"
            )
        chosen &= {int(e) for e in groups[name]}
    if not chosen:
        raise DatasetError(
            f"no episode of {source.root} is in split={split!r} and filter_key={filter_key!r}"
        )
    return sorted(chosen)


_BOOKKEEPING = ("episode", "frame_index", "is_init", ("next", "done"), ("next", "reward"))


def _select(data: TensorDictBase, keys: Sequence[NestedKey]) -> TensorDictBase:
    present = set(data.keys(True, True))
    missing = [k for k in keys if k not in present and k not in data.keys(True)]
    if missing:
        names = [str(k) for k in present]
        raise DatasetError(
            f"requested keys {missing} do not exist in the dataset{suggest(str(missing[0]), names)}; "
            f"available: {sorted(names)}"
        )
    return data.select(*keys, *(k for k in _BOOKKEEPING if k in present or k in data.keys(True)))


def _ranges(lengths: torch.Tensor) -> torch.Tensor:
    """`[0..l0-1, 0..l1-1, ...]` for a tensor of lengths."""
    total = int(lengths.sum())
    starts = torch.cumsum(lengths, 0) - lengths
    return torch.arange(total) - torch.repeat_interleave(starts, lengths)
