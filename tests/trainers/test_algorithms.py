"""The algorithm registry: every algorithm's parts are consistent and drive the trainer."""

from __future__ import annotations

import pytest
import torch

from manipagents.trainers import OfflineTrainer, build_algorithm, get_preset
from manipagents.trainers.algorithms import algorithm_builders
from manipagents.trainers.config import apply_overrides
from manipagents.trainers.evaluation import RolloutPolicy
from manipagents.trainers.offline import data_spec, make_eval_env, observation_keys

from .synthetic import SMALL_NETWORKS as TINY
from .synthetic import SyntheticSource


def _parts(name: str, source: SyntheticSource):
    cfg = apply_overrides(get_preset(f"{name}/low_dim/ph"), TINY[name])
    spec = data_spec(source, observation_keys(cfg, source))
    return cfg, spec, build_algorithm(cfg, spec, source)


def test_the_flat_algorithms_are_registered():
    assert set(TINY) <= set(algorithm_builders())


@pytest.mark.parametrize("name", sorted(TINY))
def test_optimisers_partition_the_trainable_parameters(name):
    source = SyntheticSource()
    cfg, spec, parts = _parts(name, source)
    owned = [p for group in parts.optimizers for p in group.parameters]
    assert len({id(p) for p in owned}) == len(owned), "no parameter belongs to two optimisers"
    trainable = {id(p) for p in parts.loss.parameters() if p.requires_grad}
    assert {id(p) for p in owned} == trainable, "every trainable parameter has exactly one optimiser"

    from manipagents.data.replay import make_replay_buffer

    batch = make_replay_buffer(
        source, parts.sample_kind, batch_size=8, keys=parts.sample_keys(source), seed=0, **parts.sampler_kwargs
    ).sample()
    out = parts.loss(batch)
    for group in parts.optimizers:
        assert set(group.loss_keys) <= set(out.keys()), f"{group.name} owns terms the loss does not return"
    assert set(parts.validation_keys) <= set(out.keys())

    # one step of the trainer moves every group's parameters and soft-updates the targets
    trainer = OfflineTrainer(cfg, parts, spec, train_buffer=None)
    before = {id(p): p.detach().clone() for p in owned}
    targets = {
        name: (getattr(parts.loss, f"target_{name}_params").clone(), getattr(parts.loss, f"{name}_params"))
        for name in ("qvalue_network",)
        if hasattr(parts.loss, f"target_{name}_params") and parts.updaters
    }
    trainer.optimize(batch)
    for group in parts.optimizers:
        moved = any(not torch.equal(before[id(p)], p.detach()) for p in group.parameters)
        assert moved, f"optimiser {group.name} did not change its parameters"
    for name, (old_target, online) in targets.items():
        tau = cfg.algo.tau
        expected = old_target.apply(lambda t, o: (1 - tau) * t + tau * o.detach(), online)
        new_target = getattr(parts.loss, f"target_{name}_params")
        assert all(torch.allclose(new_target.get(k), expected.get(k), atol=1e-7) for k in expected.keys(True, True))


@pytest.mark.parametrize("name", sorted(TINY))
def test_rollout_policy_runs_in_the_evaluation_env(name):
    source = SyntheticSource()
    cfg, spec, parts = _parts(name, source)
    cfg = apply_overrides(cfg, ["env=Lift", "eval.horizon=3"])
    env = make_eval_env(cfg, parts, num_envs=2, obs_mode="low_dim", seed=0)
    parts.policy.eval()
    with torch.no_grad():
        rollout = env.rollout(5, RolloutPolicy(parts.policy), break_when_any_done=False)
    env.close()
    assert rollout["action"].shape == (2, 5, 7) and rollout["action"].abs().max() <= 1.0
    assert rollout["next", "truncated"][:, 2].all(), "episodes end at the horizon"


def test_sampler_kinds_follow_the_algorithm():
    source = SyntheticSource()
    kinds = {name: _parts(name, source)[2] for name in TINY}
    assert kinds["bc"].sample_kind == "step"
    assert (kinds["bc_rnn"].sample_kind, kinds["bc_rnn"].sampler_kwargs) == ("sequence", {"seq_len": 10})
    assert kinds["bcq"].sample_kind == kinds["cql"].sample_kind == "transition"
    assert kinds["bc_rnn"].env_transforms and not kinds["bc"].env_transforms


@pytest.mark.parametrize("rollout_perturbation", [True, False])
def test_bcq_rollout_policy_perturbs_its_candidates_only_when_asked(rollout_perturbation):
    source = SyntheticSource()
    cfg = apply_overrides(get_preset("bcq/low_dim/ph"), [*TINY["bcq"], f"algo.rollout_perturbation={rollout_perturbation}"])
    parts = build_algorithm(cfg, data_spec(source, observation_keys(cfg, source)), source)
    assert parts.loss.has_actor and any(group.name == "actor" for group in parts.optimizers)  # trained either way
    assert (parts.policy.perturbation is parts.loss.actor_network) == rollout_perturbation
    assert (parts.policy.perturbation is None) != rollout_perturbation


def _cql_groups(overrides: list[str]) -> tuple[object, set[str]]:
    source = SyntheticSource()
    cfg = apply_overrides(get_preset("cql/low_dim/ph"), [*TINY["cql"], *overrides])
    parts = build_algorithm(cfg, data_spec(source, observation_keys(cfg, source)), source)
    return parts.loss, {group.name for group in parts.optimizers}


@pytest.mark.parametrize(
    ("overrides", "tuned_alpha", "dual"),
    [
        ([], True, True),  # Table 14: alpha tuned towards -|A| (robomimic's "default"), Lagrange with tau = 5
        (["algo.target_entropy=-3.5"], True, True),
        (["algo.target_entropy=none"], False, True),  # robomimic's None: alpha fixed at 1
        (["algo.lagrange_threshold=-1"], True, False),  # robomimic's negative target_q_gap: fixed cql_weight
        (["algo.lagrange_threshold=none", "algo.target_entropy=null"], False, False),
    ],
)
def test_cql_builder_tunes_only_the_weights_robomimic_tunes(overrides, tuned_alpha, dual):
    loss, groups = _cql_groups(overrides)
    assert groups == {"actor", "critic", *(["alpha"] if tuned_alpha else []), *(["alpha_prime"] if dual else [])}
    assert (loss.automatic_entropy_tuning, loss.with_lagrange) == (tuned_alpha, dual)
    assert any(p is loss.log_alpha for p in loss.parameters()) == tuned_alpha
    if tuned_alpha:
        assert loss.target_entropy_value(7) == (-3.5 if overrides == ["algo.target_entropy=-3.5"] else -7.0)
    else:
        assert float(loss.log_alpha.exp()) == 1.0


def test_cql_target_entropy_rejects_other_words_by_key():
    from manipagents.trainers import ConfigError

    assert get_preset("cql/low_dim/mh").algo.target_entropy == "auto"
    with pytest.raises(ConfigError, match="algo.target_entropy"):
        apply_overrides(get_preset("cql/low_dim/ph"), ["algo.target_entropy=default"])


def _linear_sizes(module: torch.nn.Module) -> list[tuple[int, int]]:
    return [(m.in_features, m.out_features) for m in module.modules() if isinstance(m, torch.nn.Linear)]


@pytest.mark.parametrize(
    ("overrides", "hidden"),
    [([], [1024, 1024]), (["algo.gmm_dims=[32]", "algo.gmm_num_modes=3"], [32])],
)
def test_bcq_gmm_sampler_takes_its_own_actor_sizes_not_the_vae_dims(overrides, hidden):
    """robomimic's BCQ_GMM builds its sampler from `action_sampler.actor_layer_dims` (BC's actor, 1024 x 1024)."""
    from manipagents.modules import GMMHead

    source = SyntheticSource()
    cfg = apply_overrides(get_preset("bcq/low_dim/ph"), ["algo.action_sampler=gmm", "algo.vae_dims=[16]", *overrides])
    spec = data_spec(source, observation_keys(cfg, source))
    parts = build_algorithm(cfg, spec, source)
    (head,) = [m for m in parts.loss.action_sampler.modules() if isinstance(m, GMMHead)]
    modes, obs_dim = cfg.algo.gmm_num_modes, sum(shape[-1] for shape in spec.obs_shapes.values())
    sizes = [obs_dim, *hidden, modes * (2 * spec.action_dim + 1)]
    assert _linear_sizes(head.mlp) == list(zip(sizes[:-1], sizes[1:]))
    assert (head.num_modes, head.min_std) == (modes, 1e-4)
