"""The result tables in the docs are the study scripts' output on the committed run records, verbatim.

Each generated table sits between `<!-- python examples/<script>.py --tabulate ... -->` and
`<!-- end of output -->`; the test re-runs that command on `docs/results/` and compares
(`python docs/scripts/update_tables.py` rewrites the tables after new records land).
"""

from __future__ import annotations

import runpy
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
UPDATE = runpy.run_path(str(ROOT / "docs" / "scripts" / "update_tables.py"), run_name="update_tables")


def _blocks() -> list[tuple[str, str, str]]:
    pages = sorted((ROOT / "docs").rglob("*.md"))
    return [(page.name, m.group(2), m.group(3)) for page in pages for m in UPDATE["BLOCK"].finditer(page.read_text())]


def test_the_study_page_has_generated_tables():
    commands = [command for page, command, _ in _blocks() if page == "robomimic-study.md"]
    assert len(commands) >= 2 and all(shlex.split(c)[1] == "examples/reproduce_study.py" for c in commands)


@pytest.mark.parametrize("page, command, text", _blocks(), ids=lambda value: str(value)[:60])
def test_a_docs_table_is_the_scripts_output_on_the_committed_records(page, command, text):
    args = shlex.split(command)[1:]
    assert all((ROOT / path).exists() for path in args[args.index("--tabulate") + 1:] if path.startswith("docs/"))
    assert text.strip() == UPDATE["tabulate"](command), (
        f"{page}: the table under `{command}` differs from the records (python docs/scripts/update_tables.py)"
    )
