"""Scripted operators: proficiency, quality ordering, history-dependent behaviour, failures."""

import dataclasses

import numpy as np
import pytest

from manipagents.envs import TASKS
from manipagents.envs.demonstrators import PROFILES, make_demonstrator, mg_profile, operator_style


def _run(task, profile, seed, *, max_steps=500, fixed_length=False):
    env = TASKS[task](terminate_on_success=not fixed_length)
    obs, info = env.reset(seed=seed)
    operator = make_demonstrator(task, profile, seed=seed + 1000)
    operator.reset(obs)
    stages, ever = [], False
    for t in range(max_steps):
        obs, _, terminated, _, info = env.step(operator.act(obs))
        stages.append(info["stage"])
        ever |= info["success"]
        if terminated or (operator.done and not fixed_length):
            break
    return {"success": info["success"], "ever": ever, "length": t + 1, "operator": operator, "obs": obs,
            "max_stage": max(stages)}


@pytest.mark.parametrize("task", ["Lift", "PickPlaceCan", "NutAssemblySquare", "Stack"])
def test_proficient_operator_succeeds(task):
    results = [_run(task, "ph", seed) for seed in range(4)]
    assert all(r["success"] for r in results)
    assert all(r["operator"].failures == 0 for r in results)  # one consistent strategy


def test_length_grows_as_quality_drops():
    lengths = {p: np.mean([_run("Lift", p, seed)["length"] for seed in range(8)]) for p in
               ("ph", "better", "okay", "worse")}
    assert lengths["ph"] < lengths["better"] < lengths["okay"] < lengths["worse"]
    # robomimic Table 4 (Lift): worse operators take about 3x as long as proficient ones
    assert 2.0 < lengths["worse"] / lengths["ph"] < 5.0


def test_length_ordering_on_can():
    lengths = {p: np.mean([_run("PickPlaceCan", p, seed)["length"] for seed in range(6)]) for p in
               ("ph", "better", "okay", "worse")}
    assert lengths["ph"] < lengths["better"] < lengths["okay"] < lengths["worse"]


def test_missed_grasps_are_retried():
    clumsy = dataclasses.replace(PROFILES["ph"], name="clumsy", early_close=1.0, max_attempts=3)
    result = _run("Lift", clumsy, 0)
    assert not result["success"] and result["operator"].failures == 3 and result["operator"].done
    half = dataclasses.replace(PROFILES["ph"], name="half", early_close=0.5)
    results = [_run("Lift", half, seed) for seed in range(6)]
    assert all(r["success"] for r in results)
    assert any(r["operator"].failures > 0 for r in results)  # a miss, then a successful retry


def test_hesitation_depends_on_the_episode_history():
    """Pauses appear only after failed attempts when the base pause probability is zero."""
    nervous = dataclasses.replace(
        PROFILES["ph"], name="nervous", early_close=1.0, hesitation=0.0, hesitation_growth=1.0, max_attempts=3
    )
    env = TASKS["Lift"]()
    obs, _ = env.reset(seed=1)
    operator = make_demonstrator("Lift", nervous, seed=0)
    operator.reset(obs)
    paused = {0: 0, 1: 0}
    for _ in range(300):
        action = operator.act(obs)
        paused[min(operator.failures, 1)] += operator._pause_left > 0
        obs, *_ = env.step(action)
        if operator.done:
            break
    assert paused[0] == 0 and paused[1] > 0
    # the same observation gets a different action depending on the history
    fresh = make_demonstrator("Lift", nervous, seed=0)
    fresh.reset(obs)
    assert not np.array_equal(fresh.act(obs), operator.act(obs))


def test_operators_of_one_quality_have_personal_styles():
    a, b = operator_style(PROFILES["okay"], 0), operator_style(PROFILES["okay"], 1)
    assert a != b and a.speed != PROFILES["okay"].speed
    assert operator_style(PROFILES["okay"], 0) == a  # reproducible


def test_toss_throws_the_can_out_of_the_workspace():
    result = _run("PickPlaceCan", "toss", 2)
    assert not result["success"] and result["max_stage"] >= 2  # grasped and lifted first
    can = result["obs"]["object"][:3]
    assert can[0] > 0.4 or can[2] < 0.75  # beyond the table edge or falling off it


def test_machine_generated_competence_is_graded():
    low = [_run("Lift", mg_profile(0.0), seed, max_steps=150, fixed_length=True) for seed in range(6)]
    high = [_run("Lift", mg_profile(0.85), seed, max_steps=150, fixed_length=True) for seed in range(6)]
    assert all(r["length"] == 150 for r in low + high)
    assert np.mean([r["ever"] for r in low]) <= 0.34 < np.mean([r["ever"] for r in high])


def test_machine_generated_policies_are_noisy_in_every_action_dimension():
    def rotation_spread(profile):
        env = TASKS["Lift"]()
        obs, _ = env.reset(seed=3)
        operator = make_demonstrator("Lift", profile, seed=4)
        operator.reset(obs)
        rotations = []
        for _ in range(60):
            action = operator.act(obs)
            rotations.append(action[3:6])
            obs, *_ = env.step(action)
        return np.std(rotations, axis=0)

    # a human-like operator holds the hand level (it only turns it about z, towards the
    # object); a stochastic RL policy explores every rotation (std of the correlated noise
    # 0.05 + 0.25 (1 - c) action units at competence c)
    assert (rotation_spread("ph")[:2] < 0.02).all()
    spread = rotation_spread(mg_profile(0.5))
    assert (spread > 0.08).all() and (spread < 0.4).all()


def test_unknown_profile_is_explained():
    with pytest.raises(ValueError, match="recipes"):
        make_demonstrator("Lift", "mh")
