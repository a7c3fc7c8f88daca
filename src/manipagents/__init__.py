"""manipagents: composable TorchRL agents for robot manipulation learned from demonstrations.

Subpackages:

* :mod:`manipagents.data` — LeRobot datasets (v2.x / v3.0) as TorchRL replay buffers.
* :mod:`manipagents.envs` — simulated manipulation tasks and scripted demonstrators.
* :mod:`manipagents.modules` — encoders, heads, distributions, recurrent cores.
* :mod:`manipagents.losses` — one ``LossModule`` per algorithm.
* :mod:`manipagents.trainers` — offline training loop, evaluation, checkpoints.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
