"""A small synthetic dataset with the attributes the trainer reads from a ``LeRobotSource``."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from manipagents.data.normalize import compute_stats
from manipagents.data.splits import make_splits
from manipagents.trainers.config import apply_overrides
from manipagents.trainers.presets import get_preset

OBS_SHAPES = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
IMAGE_SIZE = 24


class SyntheticSource:
    """``num_episodes`` episodes of ``length`` frames whose action is a fixed smooth
    function of the low-dim observation (so a policy can learn it), with a 90/10 split.
    ``images=True`` adds a small uint8 ``("observation", "images", "agentview")`` camera."""

    def __init__(self, num_episodes: int = 20, length: int = 30, seed: int = 0, images: bool = False):
        g = torch.Generator().manual_seed(seed)
        lengths = torch.full((num_episodes,), length, dtype=torch.long)
        n = int(lengths.sum())
        self.root = "synthetic"
        self.episode_lengths = lengths
        self.episode_starts = torch.cumsum(lengths, 0) - lengths
        self.num_episodes = num_episodes
        self.num_frames = n
        episode = torch.repeat_interleave(torch.arange(num_episodes), lengths)
        frame = torch.arange(n) - self.episode_starts[episode]
        last = frame == lengths[episode] - 1
        self.next_index = torch.where(last, torch.arange(n), torch.arange(n) + 1)
        obs = {k: torch.randn(n, d, generator=g) for k, d in OBS_SHAPES.items()}
        flat = torch.cat([obs[k] for k in sorted(obs)], -1)
        weight = torch.randn(flat.shape[-1], 7, generator=g) / flat.shape[-1] ** 0.5
        action = torch.tanh(flat @ weight)
        if images:
            obs["images"] = {
                "agentview": torch.randint(0, 256, (n, IMAGE_SIZE, IMAGE_SIZE, 3), generator=g, dtype=torch.uint8)
            }
        self._td = TensorDict(
            {
                "observation": obs,
                "action": action,
                "episode": episode,
                "frame_index": frame,
                "is_init": (frame == 0).unsqueeze(-1),
                "next": {
                    "reward": last.float().unsqueeze(-1),
                    "done": last.unsqueeze(-1),
                    "terminated": last.unsqueeze(-1),
                },
            },
            batch_size=[n],
        )
        self.splits = make_splits(num_episodes, None, seed=0)
        self.filter_keys = {"first_half": list(range(num_episodes // 2))}
        self.stats = compute_stats(self._td, [("observation", k) for k in OBS_SHAPES] + ["action"])
        self.meta = {}

    def as_tensordict(self) -> TensorDict:
        return self._td


#: the flat algorithms' networks at test size
SMALL_NETWORKS = {
    "bc": ["algo.actor.mlp_dims=[16]"],
    "bc_rnn": ["algo.rnn.hidden_size=16"],
    "bcq": ["algo.critic_dims=[16]", "algo.vae_dims=[16]", "algo.actor_dims=[16]", "algo.perturbation=true"],
    "cql": ["algo.critic_dims=[16]", "algo.actor_dims=[16]"],
}


def tiny_config(preset: str, tmp_path, *overrides: str):
    """``preset`` (a flat algorithm's) shrunk to test size: small networks, few short epochs, no rollouts."""
    return apply_overrides(
        get_preset(preset),
        [
            *SMALL_NETWORKS[preset.split("/")[0]],
            "train.num_epochs=4",
            "train.steps_per_epoch=5",
            "train.batch_size=8",
            "train.validation_batches=2",
            "eval.every_epochs=0",
            "logging.progress=false",
            f"output_dir={tmp_path}",
            *overrides,
        ],
    )
