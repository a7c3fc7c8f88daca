"""Policy selection (robomimic Sec. 4.5): best-success, lowest-validation-loss and last.

The paper evaluates every checkpoint online and reports the best; it also shows that the
two offline criteria used in practice, the lowest validation loss and the last epoch,
select much worse policies. `PolicySelection` tracks all three so a run can
report them side by side.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["EvalResult", "PolicySelection", "SELECTION_TAGS"]

SELECTION_TAGS = ("best_success", "best_valid", "last")
_LABELS = {"best_success": "best success", "best_valid": "lowest valid loss", "last": "last"}


@dataclass(frozen=True)
class EvalResult:
    """Summary of one evaluation: R rollouts of one checkpoint."""

    success_rate: float
    mean_return: float
    mean_length: float
    num_rollouts: int


class PolicySelection:
    """Which epoch each selection criterion picks, given the results seen so far.

    * `best_success`: the evaluated epoch with the highest success rate; ties go to the
      higher mean return, then to the earlier epoch.
    * `best_valid`: the epoch with the lowest validation loss (earliest on ties).
    * `last`: the latest epoch.

    >>> sel = PolicySelection()
    >>> sel.update(1, valid_loss=2.0)
    ['best_valid', 'last']
    >>> sel.update(2, valid_loss=3.0, evaluation=EvalResult(0.5, 0.5, 100.0, 10))
    ['best_success', 'last']
    >>> sel.epochs()
    {'best_success': 2, 'best_valid': 1, 'last': 2}
    """

    def __init__(self) -> None:
        self.evaluations: dict[int, EvalResult] = {}
        self.valid_losses: dict[int, float] = {}
        self.best_success: int | None = None
        self.best_valid: int | None = None
        self.last: int | None = None

    def update(self, epoch: int, *, valid_loss: float | None = None, evaluation: EvalResult | None = None) -> list[str]:
        """Record `epoch`'s results; return the tags whose checkpoint is now `epoch`."""
        if self.last is not None and epoch <= self.last:
            raise ValueError(f"epochs must increase: got {epoch} after {self.last}")
        changed = []
        if evaluation is not None:
            self.evaluations[epoch] = evaluation
            if self.best_success is None or self._success_key(epoch) > self._success_key(self.best_success):
                self.best_success = epoch
                changed.append("best_success")
        if valid_loss is not None:
            if not math.isfinite(valid_loss):
                raise ValueError(f"validation loss of epoch {epoch} is {valid_loss}")
            self.valid_losses[epoch] = valid_loss
            if self.best_valid is None or valid_loss < self.valid_losses[self.best_valid]:
                self.best_valid = epoch
                changed.append("best_valid")
        self.last = epoch
        changed.append("last")
        return changed

    def add_evaluation(self, epoch: int, evaluation: EvalResult) -> None:
        """Record a late evaluation of an already selected epoch (it does not re-rank)."""
        self.evaluations[epoch] = evaluation

    def _success_key(self, epoch: int) -> tuple[float, float, int]:
        result = self.evaluations[epoch]
        return (result.success_rate, result.mean_return, -epoch)

    def epochs(self) -> dict[str, int]:
        """The epoch each criterion selects (criteria with no data yet are left out)."""
        picks = {"best_success": self.best_success, "best_valid": self.best_valid, "last": self.last}
        return {tag: epoch for tag, epoch in picks.items() if epoch is not None}

    def unevaluated(self) -> dict[str, int]:
        """Selected epochs that have no evaluation yet (to evaluate at the end of a run)."""
        return {tag: epoch for tag, epoch in self.epochs().items() if epoch not in self.evaluations}

    def rows(self) -> list[dict[str, Any]]:
        """One row per criterion: tag, epoch, success rate, return, validation loss."""
        rows = []
        for tag in SELECTION_TAGS:
            epoch = self.epochs().get(tag)
            result = self.evaluations.get(epoch) if epoch is not None else None
            rows.append(
                {
                    "checkpoint": tag,
                    "epoch": epoch,
                    "success_rate": None if result is None else result.success_rate,
                    "mean_return": None if result is None else result.mean_return,
                    "valid_loss": self.valid_losses.get(epoch) if epoch is not None else None,
                }
            )
        return rows

    def table(self) -> str:
        """The three checkpoints side by side, as printed at the end of a run."""
        header = f"{'checkpoint':<18} {'epoch':>6} {'success rate':>12} {'return':>8} {'valid loss':>10}"
        lines = [header, "-" * len(header)]
        for row in self.rows():
            lines.append(
                f"{_LABELS[row['checkpoint']]:<18} {_fmt(row['epoch'], 'd'):>6} {_fmt(row['success_rate'], '.3f'):>12} "
                f"{_fmt(row['mean_return'], '.3f'):>8} {_fmt(row['valid_loss'], '.4f'):>10}"
            )
        return "\n".join(lines)

    def state_dict(self) -> dict[str, Any]:
        return {
            "evaluations": {int(e): asdict(r) for e, r in self.evaluations.items()},
            "valid_losses": dict(self.valid_losses),
            "best_success": self.best_success,
            "best_valid": self.best_valid,
            "last": self.last,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.evaluations = {int(e): EvalResult(**r) for e, r in state["evaluations"].items()}
        self.valid_losses = {int(e): float(v) for e, v in state["valid_losses"].items()}
        self.best_success = state["best_success"]
        self.best_valid = state["best_valid"]
        self.last = state["last"]


def _fmt(value: Any, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)
