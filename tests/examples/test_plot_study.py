"""`docs/scripts/plot_study.py`: the curves it draws are the study's periodic evaluations, in gradient steps."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "docs" / "scripts" / "plot_study.py"


def _record(algorithm: str, seed: int, rates: dict[str, float]) -> dict:
    """A run record evaluated every 10 epochs of 50 steps; epoch 13 is the end-of-run evaluation
    of the lowest-validation-loss checkpoint, which the study does not score."""
    return {
        "algorithm": algorithm, "dataset": "lift_ph", "seed": seed, "run_dir": f"runs/{algorithm}-{seed}",
        "run": {"config": {"eval": {"every_epochs": 10}, "train": {"steps_per_epoch": 50}},
                "scores": {"evaluations": {epoch: {"success_rate": rate} for epoch, rate in rates.items()}}},
    }


@pytest.fixture(scope="module")
def plot_study():
    return runpy.run_path(str(SCRIPT), run_name="plot_study")


def test_a_curve_is_the_periodic_evaluations_against_gradient_steps(plot_study):
    record = _record("bc", 0, {"10": 0.2, "13": 0.9, "20": 0.4})
    assert plot_study["steps_curve"](record) == {500: 0.2, 1000: 0.4}


def test_the_plot_draws_the_mean_over_seeds_and_their_band(plot_study, tmp_path):
    folder = tmp_path / "records"
    folder.mkdir()
    for seed, rates in enumerate(({"10": 0.2, "20": 0.4}, {"10": 0.6, "20": 1.0})):
        (folder / f"bc-lift_ph-s{seed}.json").write_text(json.dumps(_record("bc", seed, rates)))
    figure = plot_study["plot"](plot_study["STUDY"]["load_records"]([folder]), "title")
    (axis,) = figure.axes
    (line,) = axis.get_lines()
    assert list(line.get_xdata()) == [500, 1000]
    assert list(line.get_ydata()) == pytest.approx([40.0, 70.0])  # mean of 20/60 and 40/100 %
    band = axis.collections[0].get_paths()[0].vertices
    assert band[:, 1].min() == pytest.approx(20.0) and band[:, 1].max() == pytest.approx(100.0)
