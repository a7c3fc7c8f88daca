"""Operator profiles: how competent, fast, noisy and hesitant a scripted operator is.

robomimic App. B.1 collects its multi-human (MH) datasets from operators of three
qualities ("better", "okay", "worse", two of each) and its proficient-human (PH) data from
one experienced operator; less proficient operators take longer (Table 4). A profile sets
the knobs of [`ScriptedOperator`][manipagents.envs.demonstrators.operator.ScriptedOperator] that
produce those differences: speed, action noise, aiming error, missed grasps (closing too
early) followed by retries, and hesitation pauses whose probability grows with the number
of failed attempts so far (so the behaviour depends on the episode's history).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

__all__ = ["OperatorProfile", "PROFILES", "QUALITIES", "get_profile", "operator_style", "mg_profile"]


@dataclass(frozen=True)
class OperatorProfile:
    """Behaviour parameters of a scripted operator (distances in m, durations in steps).

    Attributes:
        name: profile name recorded in datasets.
        speed: largest end-effector displacement commanded per 50 ms step.
        gain: fraction of the remaining distance commanded per step (before `speed`).
        noise: standard deviation of the temporally correlated motion noise, as a fraction
            of `speed` (scaled down near the target: fine positioning is steadier).
        noise_corr: correlation of that noise between consecutive steps (0 = white).
        rotation_noise: standard deviation of the noise added to the rotation commands, in
            action units (0.5 rad per unit), with the same correlation. A stochastic RL policy
            explores every action dimension; a human operator holds the hand's orientation.
        aim_error: standard deviation of the per-attempt grasp aiming error.
        early_close: probability that an attempt closes the gripper too early, above the
            object (a missed grasp, followed by a retry).
        hesitation: probability of pausing when a new phase of the task starts.
        hesitation_growth: added to `hesitation` for every failed attempt so far.
        pause: (min, max) length of a pause.
        settle: steps waited with the gripper closing before lifting.
        slowdown: speed factor applied after every failed attempt (more careful retries).
        approach_height: height above the grasp point from which the gripper descends.
        toss: instead of placing the object, throw it out of the workspace (the failure
            half of the paired dataset, robomimic Sec. 4.2).
        persistent: keep retrying until the episode is cut (machine-generated data)
            instead of giving up after `max_attempts`.
        max_attempts: grasp attempts before the operator gives up.
    """

    name: str
    speed: float
    gain: float = 0.4
    noise: float = 0.0
    noise_corr: float = 0.8
    rotation_noise: float = 0.0
    aim_error: float = 0.001
    early_close: float = 0.0
    hesitation: float = 0.0
    hesitation_growth: float = 0.0
    pause: tuple[int, int] = (3, 8)
    settle: int = 4
    slowdown: float = 1.0
    approach_height: float = 0.06
    toss: bool = False
    persistent: bool = False
    max_attempts: int = 6


PROFILES: dict[str, OperatorProfile] = {
    "ph": OperatorProfile("ph", speed=0.01, gain=0.4, noise=0.1, aim_error=0.001, settle=5),
    "better": OperatorProfile(
        "better", speed=0.0075, gain=0.4, noise=0.35, aim_error=0.003, early_close=0.08,
        hesitation=0.12, hesitation_growth=0.15, pause=(3, 8), settle=5, slowdown=0.9,
    ),
    "okay": OperatorProfile(
        "okay", speed=0.0065, gain=0.35, noise=0.45, aim_error=0.004, early_close=0.18,
        hesitation=0.2, hesitation_growth=0.2, pause=(4, 12), settle=6, slowdown=0.85,
    ),
    "worse": OperatorProfile(
        "worse", speed=0.0045, gain=0.3, noise=0.55, aim_error=0.005, early_close=0.2,
        hesitation=0.3, hesitation_growth=0.25, pause=(6, 18), settle=8, slowdown=0.8,
    ),
}
PROFILES["toss"] = dataclasses.replace(PROFILES["ph"], name="toss", toss=True)
QUALITIES = ("better", "okay", "worse")


def get_profile(profile: str | OperatorProfile) -> OperatorProfile:
    """Look a profile up by name (`ph`, `better`, `okay`, `worse`, `toss`)."""
    if isinstance(profile, OperatorProfile):
        return profile
    if profile not in PROFILES:
        raise ValueError(
            f"unknown operator profile {profile!r}; expected one of {sorted(PROFILES)} "
            "('mh', 'paired' and 'mg' are dataset recipes of manipagents.envs.collect)"
        )
    return PROFILES[profile]


def operator_style(profile: OperatorProfile, operator: int) -> OperatorProfile:
    """Operator `operator` of a quality: the same profile with a personal style.

    robomimic's MH data come from two operators per quality. Each operator index gets a
    fixed, reproducible variation of speed (+-15%), approach height (+-2 cm) and
    hesitation (x0.7..1.3), so that operators of one quality differ (multimodal data).
    """
    rng = np.random.default_rng([operator, sum(map(ord, profile.name))])
    return dataclasses.replace(
        profile,
        speed=profile.speed * float(rng.uniform(0.85, 1.15)),
        approach_height=profile.approach_height + float(rng.uniform(-0.02, 0.02)),
        hesitation=min(1.0, profile.hesitation * float(rng.uniform(0.7, 1.3))),
    )


def mg_profile(competence: float) -> OperatorProfile:
    """A machine-generated-like policy of the given competence in `[0, 1]`.

    robomimic's MG data are rollouts of SAC checkpoints of increasing quality, most of
    them failing (App. B.1). Low competence means fast, jerky, badly aimed motion that
    mostly misses (dense coverage of the workspace around the object); competence 1 is a
    fast, mildly noisy scripted policy. The policy never gives up. Like a stochastic RL
    policy it is noisy in every action dimension, orientation included.
    """
    if not 0.0 <= competence <= 1.0:
        raise ValueError(f"competence must be in [0, 1], got {competence}")
    c = float(competence)
    return OperatorProfile(
        name="mg",
        speed=0.03,
        gain=0.5,
        noise=0.15 + 0.8 * (1.0 - c),
        noise_corr=0.5,
        rotation_noise=0.05 + 0.25 * (1.0 - c),
        aim_error=0.002 + 0.05 * (1.0 - c),
        early_close=0.1 + 0.8 * (1.0 - c),
        settle=3,
        approach_height=0.05,
        persistent=True,
    )
