"""Demonstration curriculum (Zhu et al. Sec. III-B2): stage clusters, reset distribution, seeding, errors."""

import math

import numpy as np
import pytest
import torch

from manipagents.data import LeRobotWriter, load_lerobot
from manipagents.data.errors import DatasetError
from manipagents.envs import DemoCurriculumReset, Lift, make_env
from manipagents.envs.collect import collect_dataset
from manipagents.envs.torchrl_env import ManipulationTorchEnv

RANDOM = -1  # outcome label of a reset that matched no stored state


@pytest.fixture(scope="module")
def lift_demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("curriculum")
    path = collect_dataset("Lift", "ph", 2, "low_dim", root / "lift_ph", seed=4, show_progress=False)
    return load_lerobot(path, cache_dir=root / "cache")


@pytest.fixture(scope="module")
def random_states():
    """Eight distinct random Lift initial states."""
    task = Lift()
    states = []
    for seed in range(8):
        task.reset(seed=seed)
        states.append(task.get_state())
    return np.stack(states)


def _chi2_sf(x: float, df: int) -> float:
    """P(X >= x) for a chi-square variable with an even number of degrees of freedom."""
    assert df % 2 == 0
    half = x / 2
    return math.exp(-half) * sum(half**k / math.factorial(k) for k in range(df // 2))


def _chi2(counts: np.ndarray, expected: np.ndarray) -> float:
    return float(((counts - expected) ** 2 / expected).sum())


def _outcomes(states: torch.Tensor, stored: np.ndarray) -> np.ndarray:
    """Index of the stored state each reset state equals exactly, RANDOM when none."""
    flat = states.reshape(-1, states.shape[-1]).numpy()
    equal = (flat[:, None, :] == stored[None]).all(-1)
    return np.where(equal.any(-1), equal.argmax(-1), RANDOM)


def test_clusters_follow_the_task_stage_function(lift_demos):
    curriculum = DemoCurriculumReset.from_dataset(lift_demos, eps=0.2)
    assert curriculum.task == "Lift" and curriculum.eps == 0.2
    td = lift_demos.as_tensordict()
    assert sum(len(c) for c in curriculum.clusters.values()) == lift_demos.num_frames
    # the reach stage is reached in every demonstration; success states end an episode,
    # so no stored (pre-action) state is a lift state
    assert sorted(curriculum.clusters) == [0, 1]
    task = Lift()
    for stage, states in curriculum.clusters.items():
        for state in states:
            task.set_state(state)
            assert task.stage() == stage
    # independent check: a frame's stage is the stage the previous action reached
    stage_of = {s.tobytes(): k for k, c in curriculum.clusters.items() for s in c}
    for start, length in zip(lift_demos.episode_starts.tolist(), lift_demos.episode_lengths.tolist()):
        for t in range(start + 1, start + length):
            assert stage_of[td["state"][t].numpy().tobytes()] == td["next", "stage"][t - 1].item()


def test_reset_states_are_the_stored_demonstration_states(lift_demos):
    curriculum = DemoCurriculumReset.from_dataset(lift_demos, eps=0.0)
    env = make_env("Lift", seed=0, curriculum=curriculum)
    td = lift_demos.as_tensordict()
    stored = td["state"].numpy()
    for _ in range(20):
        out = env.reset()
        row = _outcomes(out["state"], stored)[0]
        assert row != RANDOM
        torch.testing.assert_close(out["state"], td["state"][row], rtol=0, atol=0)
        torch.testing.assert_close(
            out["observation", "object"], td["observation", "object"][row], rtol=0, atol=0
        )


def test_reset_distribution_uniform_over_clusters_with_eps_random_starts(random_states):
    # clusters of unequal size: a draw uniform over clusters gives each a third of the
    # curriculum starts, one uniform over states would give 1/8, 2/8 and 5/8
    sizes, eps, rows, resets = (1, 2, 5), 0.3, 50, 60
    bounds = np.cumsum((0, *sizes))
    clusters = {k: random_states[bounds[k]:bounds[k + 1]] for k in range(3)}
    env = ManipulationTorchEnv("Lift", num_envs=rows)
    env.set_seed(0)
    env.set_reset_states(list(clusters.values()), random_reset_prob=eps)
    outcomes = np.concatenate([_outcomes(env.reset()["state"], random_states) for _ in range(resets)])
    assert len(outcomes) == rows * resets

    random_fraction = float((outcomes == RANDOM).mean())
    assert abs(random_fraction - eps) < 0.05  # binomial sd 0.008

    demo = outcomes[outcomes != RANDOM]
    cluster_of = np.repeat(np.arange(3), sizes)[demo]
    cluster_counts = np.bincount(cluster_of, minlength=3)
    uniform = np.full(3, len(demo) / 3)
    assert _chi2_sf(_chi2(cluster_counts, uniform), df=2) > 1e-4
    by_state = len(demo) * np.asarray(sizes) / sum(sizes)
    assert _chi2_sf(_chi2(cluster_counts, by_state), df=2) < 1e-12  # the test can tell them apart

    in_largest = demo[cluster_of == 2] - bounds[2]  # uniform within a cluster
    counts = np.bincount(in_largest, minlength=5)
    assert _chi2_sf(_chi2(counts, np.full(5, len(in_largest) / 5)), df=4) > 1e-4


def _reset_outcomes(env, stored: np.ndarray, resets: int) -> np.ndarray:
    """[resets, num_envs] outcome labels of `resets` full resets."""
    return np.stack([_outcomes(env.reset()["state"], stored) for _ in range(resets)])


@pytest.mark.parametrize("batched", [False, True], ids=["SerialEnv", "batched"])
def test_sub_envs_draw_independently_and_seeds_reproduce(random_states, batched):
    curriculum = DemoCurriculumReset("Lift", {0: random_states[:1], 1: random_states[1:3]}, eps=1 / 3)

    def build(seed):
        if batched:
            env = ManipulationTorchEnv("Lift", num_envs=2, curriculum=curriculum)
            env.set_seed(seed)
            return env
        return make_env("Lift", num_envs=2, seed=seed, curriculum=curriculum)

    resets = 300
    first = _reset_outcomes(build(11), random_states, resets)
    np.testing.assert_array_equal(_reset_outcomes(build(11), random_states, resets), first)
    assert (_reset_outcomes(build(12), random_states, resets) != first).any()
    # three equally likely starts (random, cluster 0, cluster 1) per sub-env
    kinds = np.where(first == RANDOM, 0, np.where(first == 0, 1, 2))
    assert (kinds[:, 0] != kinds[:, 1]).any()
    table = np.zeros((3, 3))
    np.add.at(table, (kinds[:, 0], kinds[:, 1]), 1)
    expected = table.sum(1, keepdims=True) * table.sum(0, keepdims=True) / resets
    assert _chi2_sf(_chi2(table, expected), df=4) > 1e-4  # independent draws
    # identical draws would put every reset on the diagonal; independent ones a third
    assert abs(np.trace(table) / resets - 1 / 3) < 0.12


@pytest.mark.slow
def test_parallel_env_workers_receive_the_curriculum(random_states):
    curriculum = DemoCurriculumReset("Lift", {0: random_states[:2], 1: random_states[2:4]}, eps=0.25)
    serial = make_env("Lift", num_envs=2, seed=5, curriculum=curriculum)
    parallel = make_env("Lift", num_envs=2, seed=5, parallel=True, curriculum=curriculum)
    try:
        expected = _reset_outcomes(serial, random_states, 40)
        np.testing.assert_array_equal(_reset_outcomes(parallel, random_states, 40), expected)
        assert (expected != RANDOM).mean() > 0.5
    finally:
        parallel.close()


def test_dataset_without_simulator_states_is_refused(tmp_path):
    writer = LeRobotWriter(tmp_path / "no_states", fps=20, features={
        "observation.robot0_eef_pos": {"dtype": "float32", "shape": (3,)},
        "action": {"dtype": "float32", "shape": (7,)},
    })
    writer.add_episode({"observation.robot0_eef_pos": np.zeros((4, 3), np.float32),
                        "action": np.zeros((4, 7), np.float32)}, task="lift")
    source = load_lerobot(writer.finalize(), cache_dir=tmp_path / "cache")
    with pytest.raises(DatasetError, match=r"no_states.*no 'state' feature"):
        DemoCurriculumReset.from_dataset(source, eps=0.1, task="Lift")


def test_states_that_do_not_fit_the_env_are_refused(lift_demos):
    stack_size = ManipulationTorchEnv("Stack").task.state_size
    expected = rf"lift_ph.*54 values per frame but the Stack simulator state has {stack_size}"
    with pytest.raises(DatasetError, match=expected):
        DemoCurriculumReset.from_dataset(lift_demos, eps=0.1, task="Stack")
    env = ManipulationTorchEnv("Lift")
    with pytest.raises(ValueError, match=r"Lift simulator state has 54 values, got states of shape \(2, 61\)"):
        env.set_reset_states([np.zeros((2, 61))])
    assert env.reset()["state"].shape == (54,)  # the refused states were not kept
    curriculum = DemoCurriculumReset.from_dataset(lift_demos, eps=0.1)
    with pytest.raises(ValueError, match="holds Lift states but this env runs Stack"):
        make_env("Stack", curriculum=curriculum)
    with pytest.raises(ValueError, match="eps"):
        DemoCurriculumReset("Lift", curriculum.clusters, eps=1.5)
