"""Every ```python block of the user guide (``docs/**/*.md`` but the API reference) runs.

The blocks of one page run in order in one namespace, in a scratch folder where
``path/to/dataset`` (and ``path/to/image_dataset``) are small Lift datasets collected
by the scripted demonstrators, so the pages can use the paths a reader would. A block
preceded by a ``<!-- no-test -->`` line is skipped.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
BLOCK = re.compile(r"(?P<marker><!-- no-test -->\s*\n)?```python\n(?P<code>.*?)\n```", re.DOTALL)
NEEDS_IMAGES = "path/to/image_dataset"


def snippets(page: Path) -> list[str]:
    """The runnable ```python blocks of ``page``, in order."""
    return [m["code"] for m in BLOCK.finditer(page.read_text()) if not m["marker"]]


PAGES = sorted(p for p in DOCS.rglob("*.md") if "api" not in p.relative_to(DOCS).parts and snippets(p))


@pytest.fixture(scope="session")
def datasets(tmp_path_factory):
    from manipagents.envs.collect import collect_dataset

    root = tmp_path_factory.mktemp("docs_datasets")
    low_dim = collect_dataset("Lift", "mh", 12, "low_dim", root / "lift", show_progress=False)
    return {"path/to/dataset": low_dim, "image": root / "lift_image"}


def _image_dataset(datasets) -> Path:
    from manipagents.envs.collect import collect_dataset

    path = datasets["image"]
    if not (path / "meta" / "info.json").is_file():
        collect_dataset("Lift", "ph", 2, "image", path, show_progress=False)
    return path


def test_blocks_are_found():
    assert len(PAGES) >= 5 and all(snippets(page) for page in PAGES)
    assert BLOCK.search("<!-- no-test -->\n```python\nx\n```")["marker"]


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(DOCS)) for p in PAGES])
def test_page_snippets_run(page, datasets, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MANIPAGENTS_CACHE", str(tmp_path / "cache"))
    (tmp_path / "path" / "to").mkdir(parents=True)
    os.symlink(datasets["path/to/dataset"], tmp_path / "path" / "to" / "dataset")
    blocks = snippets(page)
    if any(NEEDS_IMAGES in code for code in blocks):
        os.symlink(_image_dataset(datasets), tmp_path / "path" / "to" / "image_dataset")
    namespace: dict = {"__name__": f"docs_{page.stem}"}
    for index, code in enumerate(blocks):
        try:
            exec(compile(code, f"{page.name}[block {index}]", "exec"), namespace)
        except Exception as error:
            raise AssertionError(f"{page.name}, block {index} failed:\n{code}") from error
