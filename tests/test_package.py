"""Package-level contracts: light imports and a working console script."""

import os
import shutil
import subprocess
import sys
import sysconfig
from importlib.metadata import entry_points

import numpy as np
import pytest


def _modules_after(statement: str) -> set[str]:
    code = f"import sys; {statement}; print('\\n'.join(sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(out.stdout.split())


def test_importing_the_data_layer_does_not_import_lerobot_or_simulators():
    # torchrl.data itself imports mujoco when it is installed; count only what we add
    baseline = _modules_after("import torch, torchrl, torchrl.data")
    loaded = _modules_after("import manipagents, manipagents.data")
    assert "lerobot" not in loaded
    added = {name.split(".")[0] for name in loaded - baseline}
    for heavy in ("lerobot", "mujoco", "dm_control", "datasets", "robomimic", "torchvision", "h5py"):
        assert heavy not in added, f"import manipagents.data imported {heavy}"


def _installed_script() -> str:
    """The `manipagents` console script installed next to this interpreter (`[project.scripts]`)."""
    (entry_point,) = entry_points(group="console_scripts", name="manipagents")
    assert entry_point.value == "manipagents.cli:main"
    script = shutil.which("manipagents", path=sysconfig.get_path("scripts"))
    assert script is not None, f"no manipagents script in {sysconfig.get_path('scripts')}: run pip install -e ."
    return script


@pytest.mark.parametrize("launcher", ["console script", "python -m"])
def test_console_script_lists_its_subcommands(launcher):
    command = [_installed_script()] if launcher == "console script" else [sys.executable, "-m", "manipagents.cli"]
    out = subprocess.run([*command, "--help"], capture_output=True, text=True, check=True).stdout
    assert out.startswith("usage: manipagents ")
    assert "{info,convert,collect,train}" in out


@pytest.mark.parametrize("argv", [["--help"], ["info", "--help"], ["convert", "robomimic", "--help"]])
def test_the_command_and_its_light_subcommands_do_not_import_torch_or_mujoco(argv):
    code = (
        "import sys\nfrom manipagents.cli import main\n"
        f"try:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
        "print('heavy:', sorted({'torch', 'mujoco', 'torchrl'} & set(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().endswith("heavy: []"), out


@pytest.mark.parametrize("command, option", [("train", "--print-config"), ("collect", "--episodes")])
def test_a_heavy_subcommand_still_lists_its_own_options(command, option):
    out = subprocess.run([_installed_script(), command, "--help"], capture_output=True, text=True, check=True).stdout
    assert out.startswith(f"usage: manipagents {command} ") and option in out


def test_info_prints_the_dataset_summary(tmp_path):
    from tests.data.fixtures import write_our_dataset

    root = tmp_path / "ds"
    episodes = write_our_dataset(root, lengths=(6, 9, 7), filter_keys={"better": [0, 2], "worse": [1]})
    env = {"MANIPAGENTS_CACHE": str(tmp_path / "cache")}
    out = subprocess.run(
        [_installed_script(), "info", str(root)], capture_output=True, text=True, check=True, env={**os.environ, **env},
    ).stdout
    assert f"dataset     {root}" in out and "v3.0" in out
    assert f"frames      {sum(len(e['action']) for e in episodes)}" in out
    assert "episodes    3" in out
    assert "observation.state" in out and "float32" in out and "(3,)" in out
    assert "better       2 episodes" in out and "worse        1 episodes" in out
    action_row = next(line for line in out.split("stats")[1].splitlines() if line.strip().startswith("action"))
    first_mean = float(action_row.split("[")[1].split()[0].rstrip("]"))
    overall = np.concatenate([e["action"] for e in episodes]).mean(0)
    assert abs(first_mean - overall[0]) < 1e-3
