"""Rewrite the generated result tables of the docs from the committed run records.

    python docs/scripts/update_tables.py            # every page under docs/
    python docs/scripts/update_tables.py docs/robomimic-study.md

A generated table sits between `<!-- python examples/<script>.py --tabulate ... -->` and
`<!-- end of output -->`; this script runs each such command from the repository root and
puts its output in between. `tests/examples/test_docs_tables.py` fails while a page
differs from its commands' output.
"""

from __future__ import annotations

import argparse
import re
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BLOCK = re.compile(r"(<!-- (python examples/\S+\.py --tabulate [^\n]*?) -->\n)(.*?)(\n<!-- end of output -->)", re.DOTALL)


def tabulate(command: str) -> str:
    """The output of one `--tabulate` command, run from the repository root."""
    args = [sys.executable, *shlex.split(command)[1:]]
    return subprocess.run(args, cwd=ROOT, check=True, capture_output=True, text=True, timeout=300).stdout.strip()


def update(page: Path) -> bool:
    """Rewrite `page`'s generated tables; return whether anything changed."""
    text = page.read_text()
    new = BLOCK.sub(lambda m: m.group(1) + tabulate(m.group(2)) + m.group(4), text)
    if new != text:
        page.write_text(new)
    return new != text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pages", type=Path, nargs="*", help="Markdown pages (default: every page under docs/)")
    pages = parser.parse_args().pages or sorted((ROOT / "docs").rglob("*.md"))
    for page in pages:
        print(f"{page}: {'updated' if update(page) else 'up to date'}")


if __name__ == "__main__":
    main()
