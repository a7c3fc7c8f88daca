"""Learning end to end on Lift: BC, BC-RNN, HBC and IRIS from proficient demonstrations,
BCQ and CQL from machine-generated rollouts of mostly failing policies, GAIL + PPO online
from 30 demonstrations, each against a control that must fail.

Every offline rollout test scores its final weights with 50 rollouts from fixed initial
states (`lift_learning.success_rate`), never the best of a few evaluations; the GAIL + PPO
tests score the final weights' share of frames with the gripper within 10 cm of the cube over
20 full episodes. The `*_scores` and `*_gaps` functions take the seed, so
`docs/scripts/learning_test_seeds.py` repeats the same runs over seeds and float paths off CI
(its records: `docs/results/learning_tests.jsonl`).
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from filelock import FileLock

from manipagents.envs.rewards import LIFT_STAGES

from .lift_learning import (
    EVAL_SEED,
    lift_config,
    lift_dataset,
    success_rate,
    train_to_the_end,
    trained_and_untrained,
)


@pytest.fixture(scope="module")
def lift_ph(tmp_path_factory) -> Path:
    return lift_dataset(tmp_path_factory.mktemp("lift"), "ph")


@pytest.fixture(scope="module")
def lift_ph_30(tmp_path_factory) -> Path:
    """Zhu et al.'s demonstration budget: 30 proficient episodes."""
    return lift_dataset(tmp_path_factory.mktemp("lift"), "ph", episodes=30)


@pytest.fixture(scope="module")
def lift_mg(tmp_path_factory) -> Path:
    return lift_dataset(tmp_path_factory.mktemp("lift"), "mg")


# ---------------------------------------------------------------------------- BC family

# The BC and BC-RNN presets (Tables 6, 8) on a CI budget: 3,000 steps instead of 200,000,
# so a 10x learning rate, a floor on the GMM scales (robomimic: 1e-4), and acting with the
# most likely mode. The floor that holds at this rate differs: BC-RNN needs 0.05 (with
# 0.01 the scales of the near-constant action dimensions shrink to it, the training loss
# swings between epochs and the final weights of one seed failed every rollout,
# docs/robomimic-study.md), while BC's final weights with 0.05 scored 22-100% across
# seeds and with 0.01 98-100%.
BC_BUDGET = [
    "train.num_epochs=60",
    "train.steps_per_epoch=50",
    "train.batch_size=64",
    "algo.lr=1e-3",
    "eval.horizon=120",
    "eval.deterministic=true",
]


# BC-RNN trains for 5,000 steps: after 3,000 its training loss had settled on every seed,
# but the final weights of one seed in five scored 62% (docs/algorithms/bc-rnn.md); with
# 5,000 that seed scored 100%.
BC_RNN_EPOCHS = 100


def bc_rnn_scores(dataset: Path, out: Path, seed: int = 0) -> dict[str, float]:
    """BC-RNN-GMM (a 128-unit LSTM instead of 400) on Lift PH: trained and untrained success rates."""
    overrides = [*BC_BUDGET, f"train.num_epochs={BC_RNN_EPOCHS}", "algo.actor.min_std=0.05", "algo.rnn.hidden_size=128"]
    config = lift_config(dataset, out, "bc_rnn/low_dim/ph", overrides, seed=seed)
    assert config.algo.actor.head == "gmm" and config.algo.actor.num_modes == 5 and config.algo.rnn.seq_len == 10
    return trained_and_untrained(config)


@pytest.mark.slow
def test_bc_rnn_gmm_learns_lift_from_proficient_demonstrations(lift_ph, tmp_path):
    rates = bc_rnn_scores(lift_ph, tmp_path)
    assert rates["trained"] >= 0.8 and rates["untrained"] <= 0.1, rates


def bc_scores(dataset: Path, out: Path, seed: int = 0) -> dict[str, float]:
    """BC-GMM (the Table 6 MLP of 1024 x 1024) on Lift PH: trained and untrained success rates."""
    config = lift_config(dataset, out, "bc/low_dim/ph", [*BC_BUDGET, "algo.actor.min_std=0.01"], seed=seed)
    assert config.algo.actor.head == "gmm" and tuple(config.algo.actor.mlp_dims) == (1024, 1024)
    return trained_and_untrained(config)


@pytest.mark.slow
def test_bc_gmm_learns_lift_from_proficient_demonstrations(lift_ph, tmp_path):
    rates = bc_scores(lift_ph, tmp_path)
    assert rates["trained"] >= 0.8 and rates["untrained"] <= 0.1, rates


# ------------------------------------------------------------------------- hierarchical


# HBC's and IRIS's tables already train at 1e-3; on a CI budget: 2,000 steps of 32 windows,
# the actor's LSTM with 128 units instead of 400 and the planner's MLP 256 x 256 instead of
# 1024 x 1024. At this budget the hierarchical policies are not yet stably good (HBC on
# seed 0: 68% of 50 rollouts after 2,000 steps, 60% after 3,000; BC-RNN: 100%), so the bar is 40%. Their
# actor also lifts without a planner: following one fixed subgoal (the data's mean) it
# succeeded in 38% of the rollouts, so "planner removed" is no control that fails here.
HIERARCHICAL_BUDGET = [
    "train.num_epochs=40",
    "train.steps_per_epoch=50",
    "train.batch_size=32",
    "algo.actor.rnn.hidden_size=128",
    "algo.planner.hidden_dims=256,256",
    "eval.horizon=120",
]


def hierarchical_scores(algorithm: str, dataset: Path, out: Path, seed: int = 0) -> dict[str, float]:
    """HBC or IRIS on Lift PH: success rates of the trained policy and of the same networks untrained."""
    return trained_and_untrained(lift_config(dataset, out, f"{algorithm}/low_dim/ph", HIERARCHICAL_BUDGET, seed=seed))


hbc_scores = functools.partial(hierarchical_scores, "hbc")
iris_scores = functools.partial(hierarchical_scores, "iris")


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["hbc", "iris"])
def test_hierarchical_policies_learn_lift_from_proficient_demonstrations(algorithm, lift_ph, tmp_path):
    rates = hierarchical_scores(algorithm, lift_ph, tmp_path)
    assert rates["trained"] >= 0.4 and rates["untrained"] <= 0.1, rates


# --------------------------------------------------------------------------- offline RL


def value_gap(trainer, *, samples: int = 10) -> float:
    """Mean over a training batch and the critics of `Q(s, a_data) - Q(s, a_uniform)`, `a_uniform` ~ U[-1, 1]^|A|."""
    loss = trainer.parts.loss
    batch = trainer.train_buffer.sample()
    action = batch.get("action")
    generator = torch.Generator().manual_seed(0)
    uniform = torch.rand((samples, *action.shape), generator=generator) * 2 - 1
    with torch.no_grad():
        data = loss.qvalue_network(batch, action, params=loss.qvalue_network_params)
        ood = torch.stack([loss.qvalue_network(batch, a, params=loss.qvalue_network_params) for a in uniform])
    return float(data.mean() - ood.mean())


def cql_gaps(dataset: Path, out: Path, seed: int = 0) -> dict[str, float]:
    """CQL-Lagrange (Table 14) on Lift MG, and the same run with the conservative term off:
    how far each critic values the data's actions above uniform random actions."""
    budget = ["train.num_epochs=10", "train.steps_per_epoch=50", "train.batch_size=64"]
    gaps = {}
    for name, extra in (("conservative", []), ("no_conservative_term", ["algo.lagrange_threshold=null", "algo.cql_weight=0"])):
        config = lift_config(dataset, out / name, "cql/low_dim/mg", [*budget, *extra], seed=seed)
        gaps[name] = value_gap(train_to_the_end(config))
    return gaps


@pytest.mark.slow
def test_cql_values_the_data_actions_above_unseen_ones(lift_mg, tmp_path):
    # CQL's defining property (robomimic App. C.3): the conservative term pushes the
    # values of actions the data does not take below those it takes. Our CPU-budget Lift
    # runs do not reach a success rate to test (docs/robomimic-study.md: 0-15%).
    gaps = cql_gaps(lift_mg, tmp_path)
    assert gaps["conservative"] >= 1.0 and gaps["no_conservative_term"] <= 0.25 * gaps["conservative"], gaps


def bcq_scores(dataset: Path, out: Path, seed: int = 0) -> dict[str, float]:
    """BCQ on Lift MG: success rates of the critic's choice among 100 proposals and among 1."""
    from manipagents.modules.critics import ArgmaxQPolicy

    # The bcq/low_dim/mg preset (Table 10's MG column) for 3,000 steps instead of 200,000,
    # with the perturbation actor in the critic's target only: acting through it costs our
    # policies most of their successes (its tanh saturates at +-0.05 in six of the seven
    # action dimensions, a near state-independent push along the critic's extrapolation),
    # while training the critic without it leaves the ranking uninformative
    # (docs/robomimic-study.md). The data: 100 fixed-length rollouts of five policies of
    # graded competence, 34 of which ever succeed; 14% of the transitions are rewarded.
    config = lift_config(
        dataset, out, "bcq/low_dim/mg",
        ["train.num_epochs=60", "train.steps_per_epoch=50", "algo.rollout_perturbation=false", "eval.horizon=200"],
        seed=seed,
    )
    algo = config.algo
    assert algo.perturbation and algo.vae_kl_weight == 0.5 and algo.critic_lr == 1e-3 and algo.tau == 5e-3
    trainer = train_to_the_end(config)
    policy = trainer.parts.policy
    assert policy.perturbation is None and trainer.parts.loss.has_actor
    # the same networks acting on a single proposal: behaviour cloning through the VAE
    return {
        "ranked": success_rate(trainer),
        "one_proposal": success_rate(trainer, ArgmaxQPolicy(policy.sampler, policy.critic, num_samples=1)),
    }


@pytest.mark.slow
def test_bcq_value_ranking_learns_lift_from_machine_generated_data(lift_mg, tmp_path):
    # Seeds differ more than settings at this budget (docs/algorithms/bcq.md gives the
    # failure rate over seeds), so the criterion is over two seeds: the critic's choice
    # among 100 proposals beats a single proposal on their mean.
    runs = [bcq_scores(lift_mg, tmp_path / f"s{seed}", seed) for seed in (0, 1)]
    ranked = sum(r["ranked"] for r in runs) / len(runs)
    single = sum(r["one_proposal"] for r in runs) / len(runs)
    assert ranked >= single + 0.15, runs


# ---------------------------------------------------------------------------- GAIL + PPO

# A CI budget of the gail_ppo/low_dim/lift preset: 65,536 env frames (Zhu et al. train for
# millions), clipped PPO with GAE over 16 envs x 32 steps, a feed-forward core (the LSTM
# learns the same at twice the time per frame) and 50 updates per batch at 3e-4. At this
# budget neither variant lifts the cube reliably (docs/algorithms/gail-ppo.md); what
# separates them is the first stage. The test isolates the hybrid reward, the one thing
# `lam` changes: both variants train from the task's random initial states (no
# demonstration curriculum, which lets RL only learn near the cube from demonstration
# states and blurs the comparison at this budget), and the discriminator reads App. C's
# feature for block lifting, the gripper-to-cube displacement (entries 7-9 of Lift's
# `object` vector), standardised with a 10 cm floor on its std, so that its logit still
# changes with the distance tens of centimetres away from the demonstrations. The staged
# reward pays nothing until the gripper is within 3 cm of the cube, which random
# exploration seldom finds; the GAIL reward draws the gripper to the cube and keeps it
# there, as in the demonstrations.
GAIL_PPO_BUDGET = [
    "algo.total_frames=65536",
    "algo.num_envs=16",
    "algo.window=32",
    "algo.ppo_loss=clip",
    "algo.estimator=gae",
    "algo.lstm_hidden=null",
    "algo.policy_lr=3e-4",
    "algo.ppo_updates=50",
    "algo.curriculum=false",
    "algo.discriminator_feature_dims=[7,8,9]",
    "algo.discriminator_scale_floor=0.1",
    "eval.every_epochs=0",
    "eval.terminate_on_success=false",
    "train.num_threads=1",
]
GAIL_PPO_ROLLOUTS = 20


def gripper_to_cube(run_dir: Path, *, rollouts: int = GAIL_PPO_ROLLOUTS) -> dict[str, float]:
    """The share of frames with the gripper within 10 cm of the cube (`near`, what the tests score)
    of the final weights over `rollouts` full-length episodes from Lift's random initial states
    (mean action); for the records also the mean staged task return (App. C: reach 0.125, lift
    1.0 per step), the mean gripper-to-cube distance (m), its mean closest approach, the first and
    last frames' distance, and the share of episodes reaching each stage."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from manipagents.trainers import load_policy

    loaded = load_policy(run_dir / "checkpoints" / "last.pt")
    env = loaded.make_env(rollouts, seed=EVAL_SEED)
    horizon = loaded.config.algo.episode_length
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(horizon, loaded.policy, break_when_any_done=False)
    finally:
        env.close()
    assert rollout.shape == (rollouts, horizon), "an episode ended early"
    distance = rollout["next", "observation", "object"][..., 7:10].norm(dim=-1)  # Lift: eef - cube
    stages = rollout["next", "stage"].squeeze(-1)
    stage = stages.amax(-1)
    task_return = torch.tensor(LIFT_STAGES.values)[stages.long()].sum(-1)  # the staged reward of App. C
    return {
        "return": float(task_return.mean()),
        "distance": float(distance.mean()),
        "closest": float(distance.amin(-1).mean()),
        "final": float(distance[:, -1].mean()),
        "start": float(distance[:, 0].mean()),
        "near": float((distance < 0.1).float().mean()),
        "reach": float((stage >= 1).float().mean()),
        "lift": float((stage >= 2).float().mean()),
    }


def gail_ppo_run(dataset: Path, out: Path, seed: int, lam: float, *overrides: str) -> dict[str, float]:
    """One `GAIL_PPO_BUDGET` run of `gail_ppo/low_dim/lift` with weight `lam` of the GAIL reward:
    its final weights' scores (`gripper_to_cube`)."""
    from manipagents.trainers.online import train_online

    config = lift_config(dataset, out, "gail_ppo/low_dim/lift", [*GAIL_PPO_BUDGET, f"algo.lam={lam}", *overrides], seed=seed)
    assert config.algo.discriminator_keys == ("observation.object",)  # the object-centric mask
    return gripper_to_cube(train_online(config).run_dir)


#: the compared variants and their weight `lam` of the GAIL reward: the full model (hybrid reward) and RL only
GAIL_PPO_VARIANTS = {"full": 0.5, "rl_only": 0.0}


def gail_ppo_scores(dataset: Path, out: Path, seed: int = 0, *overrides: str) -> dict[str, dict[str, float]]:
    """Every one of `GAIL_PPO_VARIANTS` on Lift from 30 demonstrations (with `overrides` on top of
    the test's budget): each one's final weights' scores."""
    return {name: gail_ppo_run(dataset, out / name, seed, lam, *overrides) for name, lam in GAIL_PPO_VARIANTS.items()}


#: the test's seeds: it compares the two variants' mean over both runs, as the BCQ test does
GAIL_PPO_SEEDS = (0, 1)


def shared_run(tmp_path_factory, name: str, compute: Callable[[], dict[str, float]]) -> dict[str, float]:
    """`compute()` once per test session, on whichever pytest-xdist worker asks first: its scores
    are kept as `<name>.json` in the session's temporary root, which every worker shares, under a
    file lock that the other workers wait on. So the two GAIL + PPO tests, each a group of its
    own, run on two workers at once and still train the RL-only runs they both read only once."""
    root = tmp_path_factory.getbasetemp()
    folder = (root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root) / "shared_runs"
    folder.mkdir(exist_ok=True)
    result = folder / f"{name}.json"
    with FileLock(f"{result}.lock"):
        if not result.is_file():
            result.write_text(json.dumps(compute()))
        return json.loads(result.read_text())


def gail_ppo_variant(tmp_path_factory, dataset: Path, variant: str, seed: int) -> dict[str, float]:
    """One seed's run of `variant` (a key of `GAIL_PPO_VARIANTS`), trained once per session."""
    lam = GAIL_PPO_VARIANTS[variant]
    name = f"gail_ppo_{variant}_s{seed}"
    return shared_run(tmp_path_factory, name, lambda: gail_ppo_run(dataset, tmp_path_factory.mktemp(name), seed, lam))


def mean_near(runs: list[dict[str, float]]) -> float:
    """The mean over `runs` of the share of frames with the gripper within 10 cm of the cube."""
    return sum(run["near"] for run in runs) / len(runs)


# The share of frames within 10 cm of the cube, not the mean distance: a policy that presses
# on the cube sometimes launches it off the table (tests/envs/test_tasks.py, the cube-ejection
# replay), and one such flight moves the mean by metres while it moves the share by at most
# one episode's frames. Checked over seeds and float paths (every single seed clears the margin,
# the smallest by 0.150; the mean of two consecutive seeds by 0.202):
# docs/results/gail_ppo_learning_test_hybrid_reward.jsonl (docs/algorithms/gail-ppo.md).
GAIL_PPO_NEAR_MARGIN = 0.1


@pytest.mark.slow
def test_the_hybrid_reward_keeps_the_gripper_at_the_cube_where_rl_only_does_not(lift_ph_30, tmp_path_factory):
    full = [gail_ppo_variant(tmp_path_factory, lift_ph_30, "full", seed) for seed in GAIL_PPO_SEEDS]
    rl_only = [gail_ppo_variant(tmp_path_factory, lift_ph_30, "rl_only", seed) for seed in GAIL_PPO_SEEDS]
    assert mean_near(full) >= mean_near(rl_only) + GAIL_PPO_NEAR_MARGIN, (full, rl_only)


@pytest.mark.slow
@pytest.mark.timeout(5400)
def test_two_ray_collector_workers_reach_the_learning_test_threshold_of_one(lift_ph_30, ray_instance, tmp_path, tmp_path_factory):
    # the same 16 envs, stepped by two Ray workers of 8 instead of one local collector
    two = [gail_ppo_run(lift_ph_30, tmp_path / f"s{seed}", seed, 0.5, "collector.backend=ray", "collector.num_workers=2")
           for seed in GAIL_PPO_SEEDS]
    # the RL-only runs of the test above, in the other order: run beside it, each test trains one
    rl_only = [gail_ppo_variant(tmp_path_factory, lift_ph_30, "rl_only", seed) for seed in reversed(GAIL_PPO_SEEDS)]
    assert mean_near(two) >= mean_near(rl_only) + GAIL_PPO_NEAR_MARGIN, (two, rl_only)
