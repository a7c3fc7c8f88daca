"""The documentation site builds with warnings as errors (``mkdocs build --strict``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

DOCS_EXTRA = 'the docs build needs the [docs] extra: pip install -e ".[docs]"'
pytest.importorskip("mkdocs", reason=DOCS_EXTRA)
pytest.importorskip("mkdocstrings", reason=DOCS_EXTRA)


@pytest.mark.slow
def test_docs_build_without_warnings(tmp_path):
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    command = [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")]
    result = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-4000:]
    assert "WARNING" not in result.stderr, result.stderr[-4000:]
    for page in ("compose-losses", "concepts", "algorithms/cql", "robomimic-study"):
        assert (tmp_path / "site" / page / "index.html").is_file()
