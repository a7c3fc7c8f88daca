"""Online collection on every backend (local `Collector`, `MultiSyncCollector`, `RayCollector`): the workers'
frames, the policy weights and versions they act with, the curriculum's reset states, the learner's hybrid reward,
dead workers, and the config and install errors."""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys

import pytest
import torch
from torch.nn.functional import softplus
from torchrl.envs.llm.transforms.policy_version import PolicyVersion

from manipagents.data import load_lerobot
from manipagents.envs.collect import cached_demonstrations
from manipagents.envs.registry import TASKS
from manipagents.envs.torchrl_env import ManipulationTorchEnv
from manipagents.trainers import ConfigError, apply_overrides, get_preset
from manipagents.trainers.collectors import (
    POLICY_VERSION_KEY,
    CollectorWorkerError,
    LocalCollector,
    collected_batches,
    make_collector,
    worker_layout,
    worker_seeds,
)
from manipagents.trainers.offline import build_parts
from manipagents.trainers.online import _probe_spec, make_curriculum, make_training_env
from tests.trainers.test_online import TINY

SEED = 123
#: the loc bias the learner sets after batch i (the policy's mean is tanh of it once the weights are zero)
BIASES = (0.3, -0.5, 0.7)
SLOW_BACKENDS = [pytest.param(b, marks=[pytest.mark.slow, pytest.mark.timeout(600)]) for b in ("multiprocess", "ray")]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    os.environ.setdefault("MANIPAGENTS_CACHE", str(tmp_path_factory.mktemp("cache")))
    return load_lerobot(cached_demonstrations("Lift", "ph", 4, seed=0))


def _config(backend: str, *overrides: str):
    workers = 1 if backend == "local" else 2
    return apply_overrides(
        get_preset("gail_ppo/low_dim/lift"),
        [*TINY, "algo.curriculum_eps=0", f"collector.backend={backend}", f"collector.num_workers={workers}", *overrides],
    )


def _parts(config, demos):
    torch.manual_seed(0)
    return build_parts(config, _probe_spec(config), demos, torch.device("cpu"))


def _collector(config, parts, curriculum, batches: int):
    factory = functools.partial(make_training_env, config, parts, curriculum)
    return make_collector(config, factory, parts.policy, parts.loss.reward,
                          total_frames=batches * config.algo.frames_per_batch, seed=SEED)


def _loc_layer(policy) -> torch.nn.Linear:
    (layer,) = [m for name, m in policy.named_modules() if name.endswith(".loc") and isinstance(m, torch.nn.Linear)]
    return layer


# --------------------------------------------------------------------------- one scripted run per backend


@pytest.fixture(scope="module", params=["local", *SLOW_BACKENDS])
def run(request, demos):
    """Three batches; after each, the learner sets its policy's mean to `tanh(BIASES[i])`, pushes the weights,
    and changes its discriminator without telling the workers."""
    backend = request.param
    if backend == "ray":
        request.getfixturevalue("ray_instance")
    config = _config(backend)
    parts = _parts(config, demos)
    curriculum = make_curriculum(config, demos)
    discriminator = parts.loss.discriminator_loss.discriminator
    collector = _collector(config, parts, curriculum, len(BIASES))
    batches, learner_rewards = [], []
    try:
        for i, batch in enumerate(collected_batches(collector, config)):
            batches.append(batch)
            logits = discriminator(batch.select(*discriminator.in_keys).copy()).get("disc_logit")
            learner_rewards.append(softplus(logits).clamp(max=10.0).reshape(batch.shape))
            with torch.no_grad():
                layer = _loc_layer(parts.policy)
                layer.weight.zero_()
                layer.bias.fill_(BIASES[i])
                for parameter in discriminator.parameters():
                    parameter.mul_(1.5)
            collector.update_policy_weights_()
    finally:
        collector.shutdown()
    return config, parts, curriculum, batches, learner_rewards


def test_frames_arrive_from_every_worker_each_with_its_own_seeds(run):
    config, parts, curriculum, batches, _ = run
    assert [b.shape for b in batches] == [(2, 10)] * len(BIASES)
    # worker w's rows start where one env of all the batch's envs, seeded alike, starts its rows w E ..
    reference = make_training_env(config, parts, curriculum, seed=SEED)
    expected = reference.reset()["state"]
    reference.close()
    torch.testing.assert_close(batches[0][:, 0]["state"], expected, rtol=0, atol=0)
    assert not torch.equal(expected[0], expected[1])  # the control: the two workers' envs differ


def test_batches_collected_on_this_machine_are_bound_to_the_cpu(run):
    # a collector given no device keeps its carried step data without one, casting every leaf at every step
    # (Ray's gathered batches lose the device in transit, whatever the workers' collectors hold)
    config, _, _, batches, _ = run
    expected = None if config.collector.backend == "ray" else torch.device("cpu")
    assert {batch.device for batch in batches} == {expected}


def test_frames_carry_the_version_of_the_weights_the_learner_pushed(run):
    _, _, _, batches, _ = run
    for i, batch in enumerate(batches):
        assert batch[POLICY_VERSION_KEY].unique().tolist() == [i + 1]  # one push before batch 0, one after each
    first_loc = batches[0]["loc"]
    assert not torch.allclose(first_loc, torch.full_like(first_loc, first_loc.flatten()[0]))  # initial weights
    for i, batch in enumerate(batches[1:]):
        torch.testing.assert_close(batch["loc"], torch.full_like(batch["loc"], torch.tanh(torch.tensor(BIASES[i]))))


def test_the_local_collector_tags_versions_without_a_per_step_transform(demos):
    config = _config("local")
    parts = _parts(config, demos)
    collector = _collector(config, parts, None, batches=2)
    try:
        assert isinstance(collector, LocalCollector)
        assert not any(isinstance(t, PolicyVersion) for t in collector.env.transform)  # no per-step version writes
        batch = next(iter(collector))
        assert batch[POLICY_VERSION_KEY].shape == batch.shape
        assert batch[POLICY_VERSION_KEY].unique().tolist() == [collector.policy_version] == [1]
    finally:
        collector.shutdown()


def test_every_episode_starts_from_a_stored_demonstration_state(run, demos):
    _, _, curriculum, batches, _ = run
    stored = torch.as_tensor(torch.cat([torch.as_tensor(c) for c in curriculum.clusters.values()]))
    starts = torch.cat([b["state"][b["is_init"].squeeze(-1)] for b in batches])
    assert len(starts) >= 4  # batch 0's first step and the second episodes (15 steps) of both envs
    assert ((starts[:, None, :] == stored[None]).all(-1)).any(-1).all()
    other = torch.cat([b["state"][~b["is_init"].squeeze(-1)] for b in batches])
    assert not ((other[:, None, :] == stored[None]).all(-1)).any(-1).all()  # the control: later states are not


def test_the_hybrid_reward_comes_from_the_learners_current_discriminator(run):
    _, _, _, batches, learner_rewards = run
    for batch, expected in zip(batches, learner_rewards):
        nxt = batch["next"]
        torch.testing.assert_close(nxt["reward_gail"].squeeze(-1), expected)
        torch.testing.assert_close(nxt["reward"], 0.5 * nxt["reward_gail"] + 0.5 * nxt["reward_task"])
    # the control: the discriminator changed between batches, and so did the reward it gives the same frames
    assert not torch.allclose(learner_rewards[0], learner_rewards[1])


def test_every_batchs_task_reward_is_the_staged_reward_of_its_own_frames(run):
    config, _, _, batches, _ = run
    assert config.algo.reward == "staged"
    values = torch.tensor(TASKS["Lift"]().stages.values)
    for batch in batches:  # the collectors reuse their output buffers: no batch may see an earlier one's terms
        nxt = batch["next"]
        torch.testing.assert_close(nxt["reward_task"], values[nxt["stage"]])
    stages = torch.cat([b["next", "stage"].flatten() for b in batches])
    assert stages.unique().numel() > 1  # the control: the frames reach more than one stage, so the rewards differ


def test_building_a_collector_leaves_the_runs_random_stream_where_it_was(demos):
    # TorchRL runs the policy once to size its buffers, sampling from torch's global generator;
    # the actions of the run must not depend on that
    config = _config("local")
    parts = _parts(config, demos)
    state = torch.get_rng_state()
    collector = _collector(config, parts, make_curriculum(config, demos), 1)
    collector.shutdown()
    assert torch.equal(torch.get_rng_state(), state)


@pytest.mark.parametrize("backend", SLOW_BACKENDS)
def test_remote_workers_sample_the_same_exploration_noise_every_run(backend, demos, request):
    # the policy samples from each worker process's own torch generator, seeded by make_collector
    if backend == "ray":
        request.getfixturevalue("ray_instance")
    config = _config(backend)

    def noise():
        parts = _parts(config, demos)
        collector = _collector(config, parts, make_curriculum(config, demos), 2)
        try:
            batches = list(collected_batches(collector, config))
        finally:
            collector.shutdown()
        return torch.stack([(b["action"] - b["loc"]) / b["scale"] for b in batches])  # [batch, env, step, action]

    first, second = noise(), noise()
    torch.testing.assert_close(first, second, rtol=0, atol=0)
    assert not torch.allclose(first[:, 0], first[:, 1])  # the control: the two workers draw different noise


# --------------------------------------------------------------------------- dead workers


def _worker_pid(collector, backend: str, index: int) -> int:
    if backend == "multiprocess":
        return collector.procs[index].pid
    import ray

    return ray.get(collector.remote_collectors[index].__ray_call__.remote(lambda worker: os.getpid()), timeout=60)


@pytest.mark.parametrize("backend", SLOW_BACKENDS)
def test_a_killed_worker_stops_the_run_with_a_clear_error(backend, demos, request):
    if backend == "ray":
        request.getfixturevalue("ray_instance")
    config = _config(backend, "algo.curriculum=false")
    parts = _parts(config, demos)
    collector = _collector(config, parts, None, 5)
    batches = collected_batches(collector, config)
    try:
        assert next(batches).shape == (2, 10)
        os.kill(_worker_pid(collector, backend, 1), signal.SIGKILL)
        with pytest.raises(CollectorWorkerError, match=rf"collector.backend={backend}: a collector worker died .* after 1 batches"):
            next(batches)
    finally:
        collector.shutdown()


# --------------------------------------------------------------------------- config and install


def test_workers_split_the_batchs_envs_evenly_or_say_how_to():
    assert worker_layout(_config("multiprocess", "algo.num_envs=6")) == (2, 3)
    assert worker_layout(_config("multiprocess", "algo.num_envs=6", "collector.envs_per_worker=3")) == (2, 3)
    with pytest.raises(ConfigError, match=r"num_workers=2 cannot split algo.num_envs=3 .* multiple of 2"):
        worker_layout(_config("multiprocess", "algo.num_envs=3"))
    with pytest.raises(ConfigError, match=r"2 x collector.envs_per_worker=2 = 4 envs, .* set algo.num_envs=4"):
        worker_layout(_config("multiprocess", "algo.num_envs=6", "collector.envs_per_worker=2"))
    with pytest.raises(ConfigError, match="backend=local steps every env in the learner's process"):
        _config("local", "collector.num_workers=2")
    with pytest.raises(ConfigError, match=r"collector.backend must be one of \['local', 'multiprocess', 'ray'\]"):
        _config("slurm")


def test_worker_seeds_give_the_rows_of_one_env_of_all_envs():
    whole = ManipulationTorchEnv("Lift", num_envs=4)
    whole.set_seed(SEED)
    expected = whole.reset()["state"]
    parts = []
    for seed in worker_seeds(SEED, 2, 2):
        env = ManipulationTorchEnv("Lift", num_envs=2)
        env.set_seed(seed)
        parts.append(env.reset()["state"])
    torch.testing.assert_close(torch.cat(parts), expected, rtol=0, atol=0)
    assert len({tuple(s.tolist()) for s in expected}) == 4


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False)


def test_importing_the_package_never_imports_ray():
    result = _python("import sys, manipagents; print('ray' in sys.modules)")
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == "False"


def test_the_ray_backend_without_ray_says_how_to_install_it():
    code = (
        "import sys; sys.modules['ray'] = None\n"  # what an environment without Ray sees
        "from manipagents.trainers import apply_overrides, get_preset\n"
        "from manipagents.trainers.collectors import make_collector\n"
        "config = apply_overrides(get_preset('gail_ppo/low_dim/lift'), ['collector.backend=ray', 'collector.num_workers=2'])\n"
        "make_collector(config, lambda **kw: None, None, None, total_frames=10, seed=0)\n"
    )
    result = _python(code)
    assert result.returncode != 0
    assert 'ImportError: collector.backend=ray needs Ray, which is not installed: pip install -e ".[distributed]"' in result.stderr
