"""Evaluation rollouts: success rate and return of a policy in batched environments.

robomimic App. B.2: a checkpoint is scored by R rollouts of at most the task's horizon
(Table 5), an episode counting as a success if the task is solved at any step (the
evaluation envs end an episode at success). The R rollouts run `num_envs` at a time
in one batched TorchRL env; an environment that finishes its episode is reset and its
later steps are ignored until the round ends.
"""

from __future__ import annotations

from contextlib import nullcontext

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, set_interaction_type
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase

from manipagents.data.keys import key_tuple
from manipagents.data.normalize import Normalizer

from .selection import EvalResult

__all__ = ["RolloutPolicy", "evaluate", "record_video"]


class RolloutPolicy(TensorDictModuleBase):
    """A trained policy made ready for an environment.

    Reads the policy's inputs from the env's TensorDict (without modifying them),
    normalises observations as in training, runs the policy on its device, maps the
    action back to the env's range and writes the policy's outputs back.

    Args:
        policy: the rollout policy of [`AlgorithmParts`][manipagents.trainers.AlgorithmParts].
        normalizer: the training-time normaliser (None when training used raw data).
        device: the policy's device (None: the env's).
        deterministic: act with the distribution's deterministic sample (a GMM's most
            likely mode's mean) instead of sampling (with low-noise evaluation, a GMM
            then samples a mode and returns its mean, robomimic App. J).
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        *,
        normalizer: Normalizer | None = None,
        device: torch.device | str | None = None,
        deterministic: bool = False,
    ) -> None:
        super().__init__()
        self.policy = policy
        self.normalizer = normalizer
        self.device = torch.device(device) if device is not None else None
        self.deterministic = deterministic
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        inputs = tensordict.select(*self.in_keys, strict=False)
        if self.device is not None:
            inputs = inputs.to(self.device)
        if self.normalizer is not None:
            inputs = self.normalizer(inputs)
        with set_interaction_type(InteractionType.DETERMINISTIC) if self.deterministic else nullcontext():
            out = self.policy(inputs).select(*self.out_keys, strict=False)
        if self.normalizer is not None:
            out = self.normalizer.inverse(out)  # only "action" among the outputs is normalised
        tensordict.update(out.to(tensordict.device) if tensordict.device is not None else out)
        return tensordict


@torch.no_grad()
def evaluate(
    env: EnvBase,
    policy: TensorDictModuleBase,
    num_rollouts: int,
    *,
    max_steps: int,
    seed: int | None = None,
    success_key: NestedKey = ("next", "success"),
) -> EvalResult:
    """Roll `policy` out until `num_rollouts` episodes have ended; summarise them.

    Args:
        env: a batched env (`batch_size=[num_envs]`) that ends episodes by itself
            (a horizon, as `make_env` sets, and termination at success).
        policy: reads the env's TensorDict and writes `"action"`.
        num_rollouts: R.
        max_steps: safety bound on the steps of one round (the horizon).
        seed: reseed `env` first, so the same seed evaluates on the same initial states.
        success_key: the env's per-step success flag.

    The policy runs in whatever mode it is in: put it in `eval()` first (e.g. for
    low-noise GMM sampling and centre crops).
    """
    if num_rollouts < 1:
        raise ValueError(f"num_rollouts must be at least 1, got {num_rollouts}")
    if seed is not None:
        env.set_seed(seed)
    num_envs = int(np.prod(env.batch_size)) if env.batch_size else 1
    successes: list[bool] = []
    returns: list[float] = []
    lengths: list[int] = []
    while len(successes) < num_rollouts:
        wanted = min(num_envs, num_rollouts - len(successes))
        active = torch.zeros(num_envs, dtype=torch.bool)
        active[:wanted] = True
        ret = torch.zeros(num_envs, dtype=torch.float64)
        success = torch.zeros(num_envs, dtype=torch.bool)
        length = torch.zeros(num_envs, dtype=torch.long)
        td = env.reset()
        for _ in range(max_steps):
            td = policy(td)
            td, td_next = env.step_and_maybe_reset(td)
            step_success = td.get(success_key, None)
            if step_success is None:
                raise KeyError(f"the evaluation env wrote no {success_key} entry: it must flag task success per step")
            ret += td.get(("next", "reward")).reshape(num_envs).to(torch.float64) * active
            success |= step_success.reshape(num_envs).bool() & active
            length += active
            active &= ~td.get(("next", "done")).reshape(num_envs).bool()
            td = td_next
            if not active.any():
                break
        successes += success[:wanted].tolist()
        returns += ret[:wanted].tolist()
        lengths += length[:wanted].tolist()
    return EvalResult(
        success_rate=float(np.mean(successes)),
        mean_return=float(np.mean(returns)),
        mean_length=float(np.mean(lengths)),
        num_rollouts=len(successes),
    )


@torch.no_grad()
def record_video(
    env: EnvBase,
    policy: TensorDictModuleBase,
    *,
    max_steps: int,
    frame_key: NestedKey,
    seed: int | None = None,
) -> np.ndarray:
    """One episode in the first env of `env`: the frames at `frame_key` (uint8 `[T, H, W, 3]`)."""
    if seed is not None:
        env.set_seed(seed)
    td = env.reset()
    if frame_key not in td.keys(True, True):
        raise KeyError(f"the video env emits no {frame_key} frames; its entries are {sorted(map(str, td.keys(True, True)))}")
    frames = [td.get(frame_key).reshape(-1, *td.get(frame_key).shape[-3:])[0]]
    for _ in range(max_steps):
        td = policy(td)
        td, td_next = env.step_and_maybe_reset(td)
        frames.append(td.get(("next", *key_tuple(frame_key))).reshape(-1, *frames[0].shape)[0])
        if td.get(("next", "done")).reshape(-1)[0]:
            break
        td = td_next
    return torch.stack(frames).cpu().numpy()
