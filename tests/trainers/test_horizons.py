"""One horizon table: the trainers' rollouts and the envs' episodes end at the same step."""

from types import SimpleNamespace

import pytest
from torchrl.envs import StepCounter
from manipagents.envs import TASKS, make_env
from manipagents.envs.registry import HORIZONS, default_horizon
from manipagents.trainers import OfflineTrainer, TrainConfig, apply_overrides, rollout_horizon


def _max_steps(env) -> int:
    """The step at which `env` truncates its episodes: its `StepCounter`'s, or the tabletop
    env's own horizon (it counts its steps: `tests/envs/test_torchrl_env.py`)."""
    counters = [t.max_steps for t in env.transform if isinstance(t, StepCounter)]
    env.close()
    return counters[0] if counters else env.base_env.horizon


@pytest.mark.parametrize("task", sorted(TASKS))
@pytest.mark.parametrize("dataset_type", ["ph", "mh", "mg"])
def test_trainer_and_env_horizons_agree(task, dataset_type):
    config = apply_overrides(TrainConfig(), [f"env={task}", f"dataset_type={dataset_type}"])
    trainer = SimpleNamespace(config=config)  # the trainer's horizon reads only its config
    expected = HORIZONS[task].get(dataset_type, HORIZONS[task]["ph"])
    assert OfflineTrainer.horizon.fget(trainer) == rollout_horizon(task, dataset_type) == expected
    assert _max_steps(make_env(task, dataset_type=dataset_type)) == expected


def test_the_table_holds_the_papers_values():
    # robomimic Table 5
    assert [default_horizon("Lift", d) for d in ("ph", "mh", "mg")] == [400, 500, 400]
    assert default_horizon("Can", "mh") == 500 and default_horizon("square", "worse_okay") == 500
    assert (default_horizon("Transport", "mh"), default_horizon("ToolHang", "ph")) == (1100, 700)
    # Zhu et al. 2018 App. C: 500-step block stacking
    assert default_horizon("Stack", "ph") == default_horizon("Stack", "mh") == 500
    # unknown tasks take the Lift / Can row
    assert default_horizon("MyTask", "mh") == 500 and default_horizon(None, "ph") == 400


def test_the_gymnasium_registration_uses_the_table():
    for name, cls in TASKS.items():
        assert cls.default_horizon == default_horizon(name), name


@pytest.mark.parametrize("task", ["jaco/lift_brick", "jaco/stack_2_bricks_features"])
def test_jaco_horizons_are_dm_controls_time_limit(task):
    from dm_control import manipulation

    base = task.removesuffix("_features")
    dm_env = manipulation.load(f"{base.removeprefix('jaco/')}_features", seed=0)
    limit = round(dm_env._time_limit / dm_env.control_timestep())
    assert limit == 250
    assert rollout_horizon(task, "ph") == default_horizon(task) == limit
    assert _max_steps(make_env(task)) == limit
