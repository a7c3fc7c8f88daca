"""Piecewise-constant staged rewards (Zhu et al. 2018, Sec. III-B1 and App. C).

A task is split into ordered stages (e.g. *initial*, *reaching*, *lifting*, *stacking*);
the stage is a function of the current physical state only and the reward is the constant
assigned to that stage, `r(s) = values[stage(s)]`. It changes only when the task moves
from one stage to another. The last stage is task success; the sparse reward is
`1[stage(s) = last]`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["StagedReward", "highest_stage", "LIFT_STAGES", "PLACE_STAGES", "STACK_STAGES"]


@dataclass(frozen=True)
class StagedReward:
    """Stage names and their constant rewards; `values[0]` is the initial stage (0)."""

    names: tuple[str, ...]
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.names) != len(self.values) or len(self.names) < 2:
            raise ValueError(
                f"need one reward per stage and at least two stages, got {self.names} / {self.values}"
            )

    @property
    def num_stages(self) -> int:
        return len(self.names)

    @property
    def success_stage(self) -> int:
        return len(self.names) - 1

    def __call__(self, stage: int) -> float:
        return self.values[stage]


def highest_stage(reached: Sequence[bool]) -> int:
    """Index (1-based) of the last true condition in `reached`, 0 when none holds.

    `reached[k]` is the condition of stage `k + 1`; a state belongs to the highest
    stage whose condition it satisfies (a stacked block counts as stacked even once the
    gripper has left it).
    """
    for k in range(len(reached) - 1, -1, -1):
        if reached[k]:
            return k + 1
    return 0


# Zhu et al. App. C, block lifting: initial (0), reaching the block (0.125), lifting (1.0).
LIFT_STAGES = StagedReward(("initial", "reach", "lift"), (0.0, 0.125, 1.0))
# Zhu et al. App. C, block stacking: initial, reach (0.125), lift (0.25), stack (1.0).
STACK_STAGES = StagedReward(("initial", "reach", "lift", "stack"), (0.0, 0.125, 0.25, 1.0))
# Pick-and-place tasks (Can, Square), shaped like Zhu et al.'s "clearing table with a box":
# reach the object (0.125), grasp and lift it (0.25), put it in place (1.0).
PLACE_STAGES = StagedReward(("initial", "reach", "lift", "place"), (0.0, 0.125, 0.25, 1.0))
