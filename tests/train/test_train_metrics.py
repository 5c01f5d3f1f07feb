"""Classification metrics against hand-computed values, including scikit-learn's degenerate cases."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ftjax.eval.metrics import (Confusion, classification_metrics, confusion, macro_f1, mcc, precision, recall)


def test_hand_computed_case():
    # tp 3, fp 1, tn 4, fn 2 (and two unlabelled rows that must be ignored)
    y = np.array([1, 1, 1, 1, 1, 0, 0, 0, 0, 0, -1, -1])
    p = np.array([1, 1, 1, 0, 0, 1, 0, 0, 0, 0, 1, 0])
    assert confusion(y, p) == Confusion(tp=3, fp=1, tn=4, fn=2)
    assert mcc(y, p) == pytest.approx((3 * 4 - 1 * 2) / math.sqrt(4 * 5 * 5 * 6))
    f1_tr, f1_nte = 2 * 3 / (2 * 3 + 1 + 2), 2 * 4 / (2 * 4 + 2 + 1)
    assert macro_f1(y, p) == pytest.approx((f1_tr + f1_nte) / 2)
    assert precision(y, p) == pytest.approx(3 / 4) and recall(y, p) == pytest.approx(3 / 5)
    assert precision(y, p, positive=0) == pytest.approx(4 / 6) and recall(y, p, positive=0) == pytest.approx(4 / 5)
    m = classification_metrics(y, p)
    assert m["n"] == 10 and m["accuracy"] == pytest.approx(0.7)


def test_perfect_and_inverted():
    y = np.array([0, 1, 1, 0])
    assert mcc(y, y) == pytest.approx(1.0) and macro_f1(y, y) == pytest.approx(1.0)
    assert mcc(y, 1 - y) == pytest.approx(-1.0) and macro_f1(y, 1 - y) == 0.0


@pytest.mark.parametrize("y, p, want_mcc, want_f1", [
    ([1, 1, 1], [1, 1, 1], 0.0, 1.0),        # one class, all right: MCC undefined -> 0; macro over {1} only
    ([0, 0, 0], [0, 0, 0], 0.0, 1.0),
    ([1, 1, 1], [0, 0, 0], 0.0, 0.0),        # labels {1}, predictions {0}: both classes present, F1 0 each
    ([0, 1, 0, 1], [1, 1, 1, 1], 0.0, (0.0 + 2 * 2 / (2 * 2 + 2)) / 2),   # a constant prediction
    ([-1, -1], [1, 0], 0.0, 0.0),            # nothing labelled
    ([], [], 0.0, 0.0),
])
def test_degenerate_cases_follow_sklearn(y, p, want_mcc, want_f1):
    assert mcc(np.array(y, int), np.array(p, int)) == pytest.approx(want_mcc)
    assert macro_f1(np.array(y, int), np.array(p, int)) == pytest.approx(want_f1)


def test_zero_division_precision_recall():
    y = np.array([0, 0])
    p = np.array([0, 0])
    assert precision(y, p) == 0.0 and recall(y, p) == 0.0


def test_confusion_adds_up_in_pieces():
    rng = np.random.default_rng(0)
    y = rng.integers(-1, 2, 100)
    p = rng.integers(0, 2, 100)
    whole = confusion(y, p)
    parts = confusion(y[:37], p[:37]) + confusion(y[37:], p[37:])
    assert whole == parts and Confusion.from_array([whole.tp, whole.fp, whole.tn, whole.fn]) == whole


def test_against_sklearn_when_available():
    sk = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(1)
    y = rng.integers(0, 2, 200)
    p = np.where(rng.random(200) < 0.7, y, 1 - y)
    assert mcc(y, p) == pytest.approx(sk.matthews_corrcoef(y, p))
    assert macro_f1(y, p) == pytest.approx(sk.f1_score(y, p, average="macro"))
