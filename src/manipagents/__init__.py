"""manipagents: composable TorchRL agents for robot manipulation learned from demonstrations.

Subpackages:

* [`manipagents.data`][manipagents.data] — LeRobot datasets (v2.x / v3.0) as TorchRL replay buffers.
* [`manipagents.envs`][manipagents.envs] — simulated manipulation tasks and scripted demonstrators.
* [`manipagents.modules`][manipagents.modules] — encoders, heads, distributions, recurrent cores.
* [`manipagents.losses`][manipagents.losses] — one `LossModule` per algorithm.
* [`manipagents.trainers`][manipagents.trainers] — offline training loop, evaluation, checkpoints.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
