"""The documentation site builds with warnings as errors (`mkdocs build --strict`), and the
API pages show Markdown, not reStructuredText markup left raw in a docstring."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# what a reST docstring leaves on a page rendered by mkdocstrings: a role name before its
# (now code-formatted) target, or a broken double-backtick literal shown as text
RAW_REST = re.compile(r"(?<![\w:]):(?:py:)?(?:class|func|meth|mod|attr|data|exc|obj):|``")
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
    api_pages = sorted((tmp_path / "site" / "api").rglob("*.html"))
    assert len(api_pages) >= 5
    raw = {str(p.relative_to(tmp_path)): RAW_REST.findall(visible_text(p)) for p in api_pages}
    assert not {page: found for page, found in raw.items() if found}


def visible_text(page: Path) -> str:
    """The page's text outside `<code>`/`<pre>` blocks' markup: what a reader sees as prose."""
    html = page.read_text(encoding="utf-8")
    html = re.sub(r"<script.*?</script>", "", html, flags=re.S)
    return re.sub(r"<[^>]+>", "", html)


def test_raw_rest_markup_is_detected():
    # the check above can fail: a role or a double-backtick literal rendered as text is found
    assert RAW_REST.findall("see :class:LeRobotSource and ``x = 1``") == [":class:", "``", "``"]
    assert not RAW_REST.findall("see LeRobotSource and x = 1 (a `code` span)")
