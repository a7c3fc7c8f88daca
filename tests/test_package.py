"""Package-level contracts: light imports and a working console script."""

import subprocess
import sys


def _modules_after(statement: str) -> set[str]:
    code = f"import sys; {statement}; print('\\n'.join(sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(out.stdout.split())


def test_importing_the_data_layer_does_not_import_lerobot_or_simulators():
    loaded = _modules_after("import manipagents, manipagents.data")
    for heavy in ("lerobot", "mujoco", "dm_control", "datasets", "robomimic"):
        assert heavy not in loaded, f"import manipagents.data imported {heavy}"


def test_console_script_lists_its_subcommands():
    out = subprocess.run(
        [sys.executable, "-m", "manipagents.cli", "--help"], capture_output=True, text=True, check=True
    )
    for command in ("info", "convert", "collect", "train"):
        assert command in out.stdout
