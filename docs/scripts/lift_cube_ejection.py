"""Replay the Lift episode in which the gripper presses the cube into the table and the contact ejects it.

    MUJOCO_GL=egl python docs/scripts/lift_cube_ejection.py --out docs/results/lift_cube_ejection.json

Runs `replay_cube_ejection` of `tests/envs/test_tasks.py` (the start state and actions of
`tests/envs/fixtures/lift_cube_ejection.npz`, open loop) and writes one JSON record: the
cube's resting centre height, its centre height after every action, how deep it was pressed
into the table before the ejection (rest minus the lowest centre before it), the largest rise in one control step and the
step it happened at, the highest rise above rest, the command, the library versions and the
commit.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "lift_cube_ejection.json")
    args = parser.parse_args()

    sys.path.insert(0, str(ROOT))
    from manipagents.trainers.provenance import git_state, library_versions, portable_record
    from tests.envs.test_tasks import replay_cube_ejection

    code = git_state(ROOT)
    rest, heights = replay_cube_ejection()
    rises = heights - [rest, *heights[:-1]]  # the change in each control step
    step = int(rises.argmax())
    record = {
        "command": portable_record([Path(sys.executable).name, *sys.argv], Path.cwd()),
        "rest_height": round(rest, 4),
        "heights": [round(float(h), 4) for h in heights],
        "pressed_into_table": round(rest - float(heights[:step].min()), 4),  # before the cube flies
        "largest_rise_in_one_step": round(float(rises[step]), 4),
        "largest_rise_step": step,
        "highest_above_rest": round(float(heights.max()) - rest, 4),
        "versions": library_versions(),
        "code": code,
    }
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    print(json.dumps({k: v for k, v in record.items() if k not in ("heights", "versions", "code")}))


if __name__ == "__main__":
    main()
