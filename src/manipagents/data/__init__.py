"""LeRobot datasets (v2.0 / v2.1 / v3.0) as memory-mapped TensorDicts, writers and converters."""

from .convert_robomimic import convert_robomimic
from .errors import DatasetError
from .format import FeatureSpec
from .source import LeRobotSource, load_lerobot
from .writer import LeRobotWriter

__all__ = [
    "DatasetError",
    "FeatureSpec",
    "LeRobotSource",
    "LeRobotWriter",
    "convert_robomimic",
    "load_lerobot",
]
