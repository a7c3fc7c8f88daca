"""The layering contract of pyproject.toml (`[tool.importlinter]`) holds, and catches an upward import."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")

pytestmark = pytest.mark.skipif(LINT is None, reason="import-linter is not installed (pip install -e '.[dev]')")


def _lint(src: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [LINT, "--config", str(ROOT / "pyproject.toml"), "--no-cache"],
        cwd=src, env={"PYTHONPATH": str(src), "PATH": str(Path(sys.executable).parent)},
        capture_output=True, text=True, timeout=120,
    )


def test_the_library_keeps_its_layers():
    result = _lint(ROOT / "src")
    assert result.returncode == 0, result.stdout[-2000:]
    assert "1 kept, 0 broken" in result.stdout


@pytest.mark.parametrize(
    ("module", "upward"),
    [("losses/_utils.py", "manipagents.trainers.config"), ("data/keys.py", "manipagents.modules.heads")],
)
def test_a_planted_upward_import_breaks_the_contract(tmp_path, module, upward):
    copy = tmp_path / "manipagents"
    shutil.copytree(ROOT / "src" / "manipagents", copy, ignore=shutil.ignore_patterns("__pycache__"))
    assert _lint(tmp_path).returncode == 0, "the unmodified copy keeps the contract"
    planted = copy / module
    planted.write_text(planted.read_text() + f"\n\ndef _upward():\n    import {upward}  # noqa: F401\n")
    result = _lint(tmp_path)
    assert result.returncode != 0
    assert "BROKEN" in result.stdout and upward in result.stdout
