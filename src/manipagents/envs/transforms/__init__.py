"""Environment transforms for robustness (robomimic App. E.3; Zhu et al. 2018, App. B).

* `RandomCrop` — pixel-shift randomisation, centre crop in eval mode; also a
  replay-buffer transform.
* `FrameDelay` — observations held for `period` steps (sample-and-hold).
* `ActionDropping` — with probability `p` the last executed action is repeated.
* `ObservationNoise` — Gaussian noise on low-dim keys, integer noise on pixels.
* `DomainRandomization` — per-episode colours, lights, cameras and dynamics of
  MuJoCo tasks (a gymnasium wrapper, run inside each sub-env).

The TorchRL transforms keep all their state in the TensorDict (see
[`manipagents.envs.transforms._random`][manipagents.envs.transforms._random]), so they work the same on single envs,
`SerialEnv`/`ParallelEnv` and collectors.
"""

from manipagents.envs.transforms.action_dropping import ActionDropping
from manipagents.envs.transforms.domain_randomization import (
    DomainRandomization,
    DomainRandomizationConfig,
    DomainRandomizer,
)
from manipagents.envs.transforms.frame_delay import FrameDelay
from manipagents.envs.transforms.observation_noise import ObservationNoise
from manipagents.envs.transforms.random_crop import RandomCrop, crop_images

__all__ = [
    "ActionDropping",
    "DomainRandomization",
    "DomainRandomizationConfig",
    "DomainRandomizer",
    "FrameDelay",
    "ObservationNoise",
    "RandomCrop",
    "crop_images",
]
