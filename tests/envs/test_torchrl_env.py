"""TorchRL side of the tabletop tasks: specs, keys, batching, horizons, state resets."""

import functools

import numpy as np
import pytest
import torch
from torchrl.envs import Compose, InitTracker, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from manipagents.envs import default_horizon, make_env, reset_to_state
from manipagents.envs.torchrl_env import ManipulationTorchEnv, wrap_env


@pytest.mark.parametrize("task", ["Lift", "PickPlaceCan", "NutAssemblySquare", "Stack"])
@pytest.mark.parametrize("obs_mode", ["low_dim", "image", "all"])
def test_check_env_specs(task, obs_mode):
    env = make_env(task, obs_mode=obs_mode, seed=0, image_size=32)
    check_env_specs(env)


def test_nested_keys_and_signals():
    env = make_env("Stack", obs_mode="all", extra_obs=("eef_vel",), seed=0, image_size=48)
    td = env.rollout(4)
    nxt = td["next"]
    assert nxt["observation", "object"].shape == (4, 23)
    assert nxt["observation", "images", "agentview"].shape == (4, 48, 48, 3)
    assert nxt["observation", "images", "robot0_eye_in_hand"].dtype == torch.uint8
    assert nxt["observation", "robot0_eef_vel_lin"].shape == (4, 3)
    assert nxt["success"].dtype == torch.bool and nxt["success"].shape == (4, 1)
    assert nxt["stage"].dtype == torch.int64 and nxt["stage"].shape == (4, 1)
    assert td["state"].dtype == torch.float64
    assert td["is_init"][0].item() and not td["is_init"][1:].any()
    # the tensors are the gymnasium observations under nested keys
    task = env.base_env.task
    np.testing.assert_array_equal(nxt["state"][-1].numpy(), task.get_state())


def test_default_horizons_follow_robomimic_table_5():
    assert default_horizon("Lift") == 400 and default_horizon("can", "mh") == 500
    assert default_horizon("square", "worse_okay") == 500 and default_horizon("Stack") == 500
    env = make_env("Lift", seed=0)
    assert env.base_env.horizon == 400 and len(env.transform) == 0  # the env counts its own steps
    short = make_env("Lift", horizon=5, seed=0)
    td = short.rollout(20, break_when_any_done=False)
    assert td["next", "truncated"][:5].squeeze(-1).tolist() == [False] * 4 + [True]
    assert td["is_init"][5].item()  # auto-reset after the horizon


def test_success_terminates_and_is_reported():
    env = make_env("Lift", seed=0)
    td = env.reset()
    base = env.base_env.task
    cube = base.model.jnt_qposadr[base.model.joint("cube_free").id]
    base.data.qpos[cube + 2] = 0.95  # the cube high above the table
    td["action"] = torch.zeros(7)
    out = env.step(td)["next"]
    assert out["success"].item() and out["terminated"].item() and out["done"].item()
    assert out["reward"].item() == 1.0 and out["stage"].item() == 2


def test_batched_reset_to_state_restores_every_env():
    env = make_env("PickPlaceCan", num_envs=2, seed=3)
    start = env.reset()
    env.rollout(6, break_when_any_done=False)
    restored = reset_to_state(env, start["state"])
    torch.testing.assert_close(restored["state"], start["state"])
    torch.testing.assert_close(restored["observation", "object"], start["observation", "object"])
    assert start["observation", "object"][0].ne(start["observation", "object"][1]).any()
    with pytest.raises(ValueError, match="shape"):
        reset_to_state(env, start["state"][:1])


def test_demonstration_curriculum_resets():
    env = ManipulationTorchEnv("Lift")
    env.set_seed(0)
    stored = torch.stack([env.reset()["state"] for _ in range(3)])
    env.set_reset_states([stored[:1].numpy(), stored[1:].numpy()], random_reset_prob=0.0)
    for _ in range(6):
        state = env.reset()["state"]
        assert (state - stored).abs().amax(-1).min() == 0
    env.set_reset_states(None)
    assert (env.reset()["state"] - stored).abs().amax(-1).min() > 0
    with pytest.raises(ValueError, match="random_reset_prob"):
        env.set_reset_states([stored.numpy()], random_reset_prob=2.0)


def test_privileged_state_is_the_simulator_qpos_and_qvel():
    env = make_env("Lift", extra_obs=("privileged",), seed=0)
    task = env.base_env.task
    # hand free joint 7 + two fingers + cube free joint 7; velocities 6 + 2 + 6
    assert (task.model.nq, task.model.nv) == (16, 14)
    td = env.rollout(3)
    priv = td["next", "observation", "privileged_state"]
    assert priv.shape == (3, 30) and priv.dtype == torch.float32
    expected = np.concatenate([task.data.qpos, task.data.qvel]).astype(np.float32)
    np.testing.assert_array_equal(priv[-1].numpy(), expected)
    # lifting the cube by 10 cm changes exactly its height entry
    cube_z = task.model.jnt_qposadr[task.model.joint("cube_free").id] + 2
    task.data.qpos[cube_z] += 0.1
    moved = env.reset(state=task.get_state())["observation", "privileged_state"]
    changed = (moved != priv[-1]).nonzero().flatten().tolist()
    assert changed == [cube_z]
    assert moved[cube_z].item() == pytest.approx(priv[-1, cube_z].item() + 0.1, abs=1e-6)


def _fixed_actions(env, steps):
    actions = iter(torch.rand(steps, *env.action_spec.shape, generator=torch.Generator().manual_seed(0)) * 2 - 1)
    return lambda td: td.set("action", next(actions))


def test_batched_env_emits_what_a_serial_env_of_single_envs_emits():
    def wrap(base):
        return TransformedEnv(base, Compose(StepCounter(max_steps=4), InitTracker()))

    kwargs = dict(reward="staged", extra_obs=("privileged",))
    serial = wrap(SerialEnv(3, functools.partial(ManipulationTorchEnv, "Lift", **kwargs)))
    batched = wrap(ManipulationTorchEnv("Lift", num_envs=3, **kwargs))
    check_env_specs(batched)
    assert batched.set_seed(7) == serial.set_seed(7)
    a = serial.rollout(10, _fixed_actions(serial, 10), break_when_any_done=False)
    b = batched.rollout(10, _fixed_actions(batched, 10), break_when_any_done=False)
    assert b.batch_size == a.batch_size == (3, 10)
    assert set(b.keys(True, True)) == set(a.keys(True, True))
    for key in a.keys(True, True):
        torch.testing.assert_close(b[key], a[key], rtol=0, atol=0, msg=f"{key} differs")
    assert a["is_init"][:, 4].all()  # the horizon reset happened inside the rollout


@pytest.mark.parametrize("num_envs", [None, 3])
def test_counting_steps_in_the_env_equals_step_counter_and_init_tracker(num_envs):
    """`ManipulationTorchEnv(horizon=4)` against the same env under `StepCounter(4)` + `InitTracker()`:
    every key equal, through a partial reset that puts the tasks' episodes out of step and
    the horizon resets `rollout` makes after it."""
    kwargs = dict(num_envs=num_envs, reward="staged")
    wrapped = wrap_env(lambda: ManipulationTorchEnv("Lift", **kwargs), horizon=4)
    native = wrap_env(lambda: ManipulationTorchEnv("Lift", horizon=4, **kwargs), horizon=None)
    check_env_specs(native)
    assert set(native.observation_spec.keys(True, True)) == set(wrapped.observation_spec.keys(True, True))
    assert native.full_done_spec == wrapped.full_done_spec
    runs = []
    for env in (wrapped, native):
        env.set_seed(7)
        policy = _fixed_actions(env, 14)
        head = env.rollout(2, policy, break_when_any_done=False)
        td = env.reset(head[..., -1]["next"].exclude("reward").set("_reset", torch.tensor([[False], [True], [False]])
                       if num_envs else torch.tensor([True])))
        tail = env.rollout(12, policy, auto_reset=False, tensordict=td, break_when_any_done=False)
        runs.append(torch.cat([head, tail], -1))
    a, b = runs
    assert set(b.keys(True, True)) == set(a.keys(True, True))
    for key in a.keys(True, True):
        torch.testing.assert_close(b[key], a[key], rtol=0, atol=0, msg=f"{key} differs")
    counts = a["next", "step_count"].reshape(-1, 14)
    if num_envs:  # task 1 restarted after 2 steps: its horizon falls 2 steps after the others'
        assert counts[0, :6].tolist() == [1, 2, 3, 4, 1, 2] and counts[1, :6].tolist() == [1, 2, 1, 2, 3, 4]
        assert a["is_init"][:, 2].tolist() == [[False], [True], [False]]
    else:
        assert counts[0, :7].tolist() == [1, 2, 1, 2, 3, 4, 1]


def test_wrap_env_refuses_counting_steps_twice_or_not_at_all():
    with pytest.raises(ValueError, match="already counts its steps"):
        wrap_env(lambda: ManipulationTorchEnv("Lift", horizon=4), horizon=4)
    with pytest.raises(ValueError, match="emits no 'step_count'"):
        wrap_env(lambda: ManipulationTorchEnv("Lift"), horizon=None)
    with pytest.raises(ValueError, match="horizon must be"):
        ManipulationTorchEnv("Lift", horizon=0)


def test_batched_env_images_and_specs():
    env = ManipulationTorchEnv("Stack", num_envs=2, obs_mode="all", image_size=32)
    check_env_specs(env)
    td = env.rollout(2)
    assert td["next", "observation", "images", "agentview"].shape == (2, 2, 32, 32, 3)
    with pytest.raises(RuntimeError, match="tasks"):
        env.task


def test_batched_env_partial_and_state_resets():
    env = ManipulationTorchEnv("PickPlaceCan", num_envs=3)
    env.set_seed(1)
    start = env.reset()
    td = start.set("action", torch.zeros(3, 7))
    after = env.step(td)["next"]
    time_of = 0  # the flat state starts with the simulation time
    assert (after["state"][:, time_of] > 0).all()
    after["_reset"] = torch.tensor([[True], [False], [True]])
    out = env.reset(after)
    assert out["state"][:, time_of].tolist() == [0.0, after["state"][1, time_of].item(), 0.0]
    torch.testing.assert_close(out["state"][1], after["state"][1], rtol=0, atol=0)
    assert env.tasks[1].data.time > 0  # the unmarked task was not reset

    torch.testing.assert_close(env.reset(state=start["state"])["state"], start["state"], rtol=0, atol=0)
    wrapped = TransformedEnv(env, StepCounter())
    restored = reset_to_state(wrapped, start["state"])  # one state per task (list_of_kwargs)
    torch.testing.assert_close(restored["state"], start["state"], rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"batch of 3 PickPlaceCan tasks"):
        env.reset(state=start["state"][:2])
    with pytest.raises(TypeError, match="unexpected keyword"):
        env.reset(stat=start["state"])


@pytest.mark.slow
def test_parallel_env_matches_serial_env():
    serial = make_env("Lift", num_envs=2, seed=5)
    parallel = make_env("Lift", num_envs=2, seed=5, parallel=True)
    try:
        check_env_specs(parallel)
        serial.set_seed(5)
        parallel.set_seed(5)
        a = serial.rollout(5, break_when_any_done=False)
        actions = a["action"]
        td = parallel.reset()
        for t in range(5):
            td["action"] = actions[:, t]
            td = parallel.step(td)
            torch.testing.assert_close(td["next", "state"], a["next", "state"][:, t])
            td = td["next"]
        restored = reset_to_state(parallel, a["state"][:, 0])
        torch.testing.assert_close(restored["state"], a["state"][:, 0])
    finally:
        parallel.close()


def test_unknown_task_names_are_explained():
    with pytest.raises(ValueError, match="did you mean"):
        make_env("Lfit")
