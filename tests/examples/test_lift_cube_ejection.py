"""`docs/scripts/lift_cube_ejection.py`: the record of the replayed Lift cube ejection."""

from __future__ import annotations

import json
import runpy
import sys
from pathlib import Path

from manipagents.trainers.provenance import library_versions
from tests.envs.test_tasks import replay_cube_ejection

SCRIPT = Path(__file__).resolve().parents[2] / "docs" / "scripts" / "lift_cube_ejection.py"


def test_the_record_holds_the_replayed_heights_and_what_they_show(monkeypatch, tmp_path):
    out = tmp_path / "ejection.json"
    monkeypatch.setattr(sys, "argv", ["lift_cube_ejection.py", "--out", str(out)])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    record = json.loads(out.read_text())
    rest, heights = replay_cube_ejection()
    assert record["heights"] == [round(float(h), 4) for h in heights] and record["rest_height"] == round(rest, 4)
    # a hand loop over the replay: the largest rise in one step, and the lowest centre before it
    previous, largest, step = rest, -1.0, -1
    for t, h in enumerate(heights):
        if h - previous > largest:
            largest, step = h - previous, t
        previous = h
    assert record["largest_rise_step"] == step and abs(record["largest_rise_in_one_step"] - largest) < 1e-4
    assert abs(record["pressed_into_table"] - (rest - min(heights[:step]))) < 1e-4
    assert abs(record["highest_above_rest"] - (max(heights) - rest)) < 1e-4
    assert record["command"][1].endswith("docs/scripts/lift_cube_ejection.py") and record["versions"] == library_versions()
    assert record["code"] is None or len(record["code"]["commit"]) == 40
