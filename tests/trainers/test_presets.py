"""Every preset resolves to the config recorded in tests/trainers/fixtures/presets_before_relayout.json."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from manipagents.trainers import config_to_dict, get_preset, preset_names

FIXTURE = Path(__file__).parent / "fixtures" / "presets_before_relayout.json"

# Options removed since the fixture was recorded because nothing read them: the
# deterministic BC loss always weighs its main term by 1 (`BCConfig.l2_weight`).
REMOVED = (("algo", "l2_weight"), ("algo", "actor", "l2_weight"))
# Sections added since, with the value every recorded preset now has: how an online
# algorithm collects (the offline algorithms never read it).
ADDED = {
    "collector": {"backend": "local", "num_workers": 1, "envs_per_worker": None, "address": None, "cpus_per_worker": 1.0},
}
# Fields added to existing sections since, with their defaults: compiled training steps
# (`train.compile`, off by default, and its `torch.compile` mode), and robomimic's
# learning-rate schedule (none by default, as in robomimic's presets).
ADDED_FIELDS = {
    ("train", "compile"): False,
    ("train", "compile_mode"): "default",
    ("train", "lr_schedule"): "multistep",
    ("train", "lr_epoch_schedule"): [],
    ("train", "lr_decay_factor"): 0.1,
}


def _recorded() -> dict[str, dict]:
    presets = json.loads(FIXTURE.read_text())
    for config in presets.values():
        for path in REMOVED:
            node = config
            for part in path[:-1]:
                node = node.get(part) if isinstance(node, dict) else None
            if isinstance(node, dict):
                node.pop(path[-1], None)
        config.update(copy.deepcopy(ADDED))
        for (*path, name), value in ADDED_FIELDS.items():
            node = config
            for part in path:
                node = node[part]
            node[name] = value
    return presets


RECORDED = _recorded()


def test_every_recorded_preset_still_exists():
    # algorithms added since the fixture was recorded bring presets of their own
    assert set(RECORDED) <= set(preset_names())


@pytest.mark.parametrize("name", sorted(RECORDED))
def test_preset_resolves_to_the_recorded_config(name):
    assert config_to_dict(get_preset(name)) == RECORDED[name]


def test_the_removed_options_were_recorded_and_are_gone():
    recorded = json.loads(FIXTURE.read_text())
    assert recorded["bc/low_dim/ph"]["algo"]["l2_weight"] == 1.0
    assert recorded["hbc/low_dim/ph"]["algo"]["actor"]["l2_weight"] == 1.0
    assert "l2_weight" not in config_to_dict(get_preset("bc/low_dim/ph"))["algo"]
    assert "l2_weight" not in config_to_dict(get_preset("hbc/low_dim/ph"))["algo"]["actor"]
    # a copy of a recorded config with one value changed would not compare equal
    changed = copy.deepcopy(RECORDED["bc/low_dim/ph"])
    changed["algo"]["lr"] *= 2
    assert config_to_dict(get_preset("bc/low_dim/ph")) != changed


def test_the_added_fields_were_not_recorded():
    recorded = json.loads(FIXTURE.read_text())
    for (*path, name) in ADDED_FIELDS:
        node = recorded["bc/low_dim/ph"]
        for part in path:
            node = node[part]
        assert name not in node
