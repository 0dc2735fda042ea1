"""bench/calibrated_rule.py: the calibrated centroid rule's fit and probabilities, exact on tiny
arrays, and its count of the drives that reach the MetaDrive targets."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_calibrated_rule", ROOT / "bench" / "calibrated_rule.py")
calibrated = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = calibrated
_spec.loader.exec_module(calibrated)


def test_probabilities_are_a_softmax_of_scaled_cosines_plus_biases() -> None:
    cos = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]])
    p = calibrated.calibrated_probabilities(cos, np.array([2.0, 0.0, np.log(3.0)]))
    e = np.exp([2.0, 0.0]), np.exp([0.0, 2.0]), np.exp([1.0, 1.0])
    expected = np.array([[e[0][0], 3 * e[0][1]], [e[1][0], 3 * e[1][1]], [e[2][0], 3 * e[2][1]]])
    np.testing.assert_allclose(p, expected / expected.sum(axis=1, keepdims=True), rtol=1e-12)
    # without biases the most probable class is the nearest centroid, as in the kept rule
    p0 = calibrated.calibrated_probabilities(cos[:2], np.array([5.0, 0.0, 0.0]))
    assert p0.argmax(axis=1).tolist() == [0, 1]


def test_the_fit_learns_the_bias_a_class_imbalance_calls_for() -> None:
    # Class 1 is three times as common where the cosines are equal: its bias comes out log(3)
    # above class 0's, and frames whose cosines differ are told apart by the scale.
    cos = np.array([[0.5, 0.5]] * 4 + [[0.9, 0.1]] * 20 + [[0.1, 0.9]] * 20)
    labels = np.array([0, 1, 1, 1] + [0] * 20 + [1] * 20)
    params = calibrated.fit_calibration(cos, labels)
    assert abs((params[2] - params[1]) - np.log(3.0)) < 0.05
    p = calibrated.calibrated_probabilities(cos, params)
    assert p[4:24, 0].min() > 0.95 and p[24:, 1].min() > 0.95
    # frames without a label (-1) take no part
    same = calibrated.fit_calibration(np.vstack([cos, [[0.9, 0.1]] * 5]), np.concatenate([labels, [-1] * 5]))
    np.testing.assert_allclose(same, params, atol=1e-6)


def test_target_counts_count_each_target_and_both() -> None:
    drives = [{"strict": 0.92, "balanced": 0.85}, {"strict": 0.95, "balanced": 0.70},
              {"strict": 0.80, "balanced": 0.81}, {"strict": 0.90, "balanced": 0.80}]
    assert calibrated.target_counts(drives) == {"drives": 4, "balanced_80": 3, "strict_90": 3, "both": 2,
                                                "mean_strict": 0.8925, "mean_balanced": 0.79}
