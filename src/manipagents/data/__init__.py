"""LeRobot datasets (v2.0 / v2.1 / v3.0) as memory-mapped TensorDicts and TorchRL replay buffers.

* `load_lerobot` opens a local dataset folder as a `LeRobotSource`;
* `make_replay_buffer` samples steps, sequences, subgoals or transitions from it;
* `Normalizer` / `compute_stats` normalise observations and actions;
* `LeRobotWriter` writes v3.0 datasets (with `write_checksums` digests that
  `load_lerobot` verifies); `convert_robomimic` converts
  robomimic hdf5 files.
"""

from .checksums import verify_checksums, write_checksums
from .convert_robomimic import convert_robomimic
from .errors import DatasetError
from .format import FeatureSpec
from .keys import feature_to_key, key_to_feature
from .normalize import Normalizer, compute_stats
from .replay import EpisodeSampler, EpisodeStorage, SampleSpec, make_replay_buffer, select_episodes
from .source import LeRobotSource, load_lerobot
from .splits import make_splits
from .writer import LeRobotWriter

__all__ = [
    "DatasetError",
    "EpisodeSampler",
    "EpisodeStorage",
    "FeatureSpec",
    "LeRobotSource",
    "LeRobotWriter",
    "Normalizer",
    "SampleSpec",
    "compute_stats",
    "convert_robomimic",
    "feature_to_key",
    "key_to_feature",
    "load_lerobot",
    "make_replay_buffer",
    "make_splits",
    "select_episodes",
    "verify_checksums",
    "write_checksums",
]
