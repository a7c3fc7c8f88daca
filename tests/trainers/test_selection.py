"""Policy selection (robomimic Sec. 4.5) on a scripted sequence of epochs."""

from __future__ import annotations

import pytest

from manipagents.trainers.selection import EvalResult, PolicySelection


def ev(success: float, ret: float | None = None) -> EvalResult:
    return EvalResult(success_rate=success, mean_return=success if ret is None else ret, mean_length=100.0, num_rollouts=50)


def test_three_criteria_on_a_scripted_run():
    # validation loss is lowest early, success peaks late (the pattern of Fig. G.1)
    script = [
        (1, 3.0, None),
        (2, 1.0, ev(0.2)),
        (3, 1.5, None),
        (4, 2.0, ev(0.8)),
        (5, 2.5, None),
        (6, 3.0, ev(0.6)),
    ]
    sel = PolicySelection()
    changed = [sel.update(epoch, valid_loss=loss, evaluation=result) for epoch, loss, result in script]
    assert changed == [
        ["best_valid", "last"],
        ["best_success", "best_valid", "last"],
        ["last"],
        ["best_success", "last"],
        ["last"],
        ["last"],
    ]
    assert sel.epochs() == {"best_success": 4, "best_valid": 2, "last": 6}
    assert sel.unevaluated() == {}
    rows = {row["checkpoint"]: row for row in sel.rows()}
    assert rows["best_success"]["success_rate"] == 0.8 and rows["best_success"]["valid_loss"] == 2.0
    assert rows["best_valid"]["success_rate"] == 0.2 and rows["best_valid"]["valid_loss"] == 1.0
    assert rows["last"]["success_rate"] == 0.6
    table = sel.table()
    assert "best success" in table and "lowest valid loss" in table and "0.800" in table


def test_ties_break_on_return_then_earliest_epoch():
    sel = PolicySelection()
    sel.update(1, evaluation=ev(0.5, ret=0.5))
    assert sel.update(2, evaluation=ev(0.5, ret=0.7)) == ["best_success", "last"]
    assert sel.update(3, evaluation=ev(0.5, ret=0.7)) == ["last"]
    sel.update(4, valid_loss=1.0)
    assert sel.update(5, valid_loss=1.0) == ["last"], "equal validation loss keeps the earlier epoch"
    assert sel.epochs() == {"best_success": 2, "best_valid": 4, "last": 5}


def test_unevaluated_selections_and_late_evaluations():
    sel = PolicySelection()
    sel.update(1, valid_loss=0.5)
    sel.update(2, valid_loss=0.9, evaluation=ev(0.4))
    assert sel.unevaluated() == {"best_valid": 1}
    sel.add_evaluation(1, ev(0.9))
    assert sel.unevaluated() == {}
    assert sel.epochs()["best_success"] == 2, "a late evaluation does not re-rank"


def test_no_validation_and_no_evaluation():
    sel = PolicySelection()
    sel.update(1)
    assert sel.epochs() == {"last": 1}
    assert [r["epoch"] for r in sel.rows()] == [None, None, 1]
    assert "n/a" in sel.table()


def test_state_round_trip_and_checks():
    sel = PolicySelection()
    sel.update(1, valid_loss=2.0, evaluation=ev(0.1))
    sel.update(2, valid_loss=1.0)
    other = PolicySelection()
    other.load_state_dict(sel.state_dict())
    assert other.epochs() == sel.epochs() and other.evaluations == sel.evaluations
    with pytest.raises(ValueError, match="epochs must increase"):
        sel.update(2)
    with pytest.raises(ValueError, match="validation loss of epoch 3 is nan"):
        sel.update(3, valid_loss=float("nan"))
