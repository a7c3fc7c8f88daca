"""Every example answers `--help` with its description and every flag its docstring mentions."""

from __future__ import annotations

import re
import runpy
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).resolve().parents[2] / "examples").glob("*.py"))
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")


def _help(script: Path, monkeypatch, capsys) -> str:
    monkeypatch.setattr(sys, "argv", [str(script), "--help"])
    with pytest.raises(SystemExit) as exit_info:
        runpy.run_path(str(script), run_name="__main__")
    assert exit_info.value.code == 0
    return capsys.readouterr().out


def test_every_example_is_listed():
    assert {p.name for p in EXAMPLES} >= {"train_iris.py", "train_bc_rnn.py", "reproduce_study.py"}


@pytest.mark.parametrize("script", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_help_describes_the_script_and_its_documented_flags(script, monkeypatch, capsys):
    out = _help(script, monkeypatch, capsys)
    usage = out.split("\n\n")[0]
    assert usage.startswith(f"usage: {script.name} ")
    docstring = runpy.run_path(str(script), run_name="not_main")["__doc__"]
    assert docstring.strip().splitlines()[0] in out
    documented = set(FLAG.findall(docstring))
    assert documented, f"{script.name}'s docstring shows no command line"
    assert documented <= set(FLAG.findall(usage)), f"{script.name} documents flags it lacks"
