"""Domain randomisation wired through ``make_env``: re-sampled per reset, seeded by the env."""

import numpy as np
import torch

from manipagents.envs import make_env
from manipagents.envs.transforms import DomainRandomizationConfig


def _table_friction_and_mass(env):
    task = env.base_env.task
    return task.model.geom_friction[:, 0].copy(), task.model.body_mass.copy()


def test_every_reset_resamples_the_model_and_seeds_reproduce_it():
    cfg = DomainRandomizationConfig()
    env = make_env("Lift", seed=3, domain_randomization=cfg)
    nominal = make_env("Lift", seed=3)
    env.reset()
    first = _table_friction_and_mass(env)
    env.reset()
    second = _table_friction_and_mass(env)
    base = _table_friction_and_mass(nominal)
    assert not np.allclose(first[0], second[0]), "friction was not re-sampled at reset"
    assert not np.allclose(first[1], base[1]), "masses were not randomised"

    again = make_env("Lift", seed=3, domain_randomization=cfg)
    again.reset()
    np.testing.assert_array_equal(_table_friction_and_mass(again)[0], first[0])
    td = env.rollout(5, break_when_any_done=False)
    assert torch.isfinite(td["next", "observation", "object"]).all()
