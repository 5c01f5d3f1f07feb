"""Binary classification metrics from labels and predictions (host numpy), as scikit-learn computes them.

Class 1 is TR (traversable), class 0 NTE. Every function takes `labels [N]` and `preds [N]` (ints 0/1; rows
with a label < 0, unlabelled, are ignored) or a confusion count, so large sets can be accumulated in pieces
(`confusion` + `from_confusion`). Degenerate cases follow scikit-learn (zero_division=0): a precision, recall or
F1 whose denominator is 0 is 0, and the MCC is 0 whenever it is undefined (a row or column of the confusion
matrix is empty). The macro F1 averages the F1 of both classes (scikit-learn's `classification_report`
"macro avg", which the reference reports) over the classes present in labels or predictions.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ftjax.errors import InputError


@dataclass(frozen=True)
class Confusion:
    """Counts over labelled rows: tp (1 predicted 1), fp (0 predicted 1), tn (0 predicted 0), fn (1 predicted 0)."""

    tp: int = 0
    fp: int = 0
    tn: int = 0
    fn: int = 0

    def __add__(self, other: "Confusion") -> "Confusion":
        return Confusion(self.tp + other.tp, self.fp + other.fp, self.tn + other.tn, self.fn + other.fn)

    @property
    def n(self) -> int:
        return self.tp + self.fp + self.tn + self.fn

    @staticmethod
    def from_array(a) -> "Confusion":
        """From a [4] array (tp, fp, tn, fn)."""
        tp, fp, tn, fn = (int(v) for v in np.asarray(a).reshape(4))
        return Confusion(tp, fp, tn, fn)


def confusion(labels, preds) -> Confusion:
    """labels [N] int (1, 0, or < 0 = ignored), preds [N] int/bool (nonzero = 1)."""
    y = np.asarray(labels).reshape(-1)
    p = np.asarray(preds).reshape(-1)
    if y.shape != p.shape:
        raise InputError(f"metrics: {y.shape[0]} labels but {p.shape[0]} predictions")
    keep = y >= 0
    y = y[keep] > 0
    p = p[keep] != 0
    return Confusion(int(np.sum(y & p)), int(np.sum(~y & p)), int(np.sum(~y & ~p)), int(np.sum(y & ~p)))


def _div(a, b) -> float:
    return float(a) / float(b) if b else 0.0


def mcc_from(c: Confusion) -> float:
    """Matthews correlation coefficient; 0 when undefined (sklearn)."""
    tp, fp, tn, fn = (float(v) for v in (c.tp, c.fp, c.tn, c.fn))
    den = (tp + fp) * (tp + fn) * (tn + fp) * (tn + fn)
    if den == 0:
        return 0.0
    return (tp * tn - fp * fn) / math.sqrt(den)


def precision_from(c: Confusion, positive: int = 1) -> float:
    return _div(c.tp, c.tp + c.fp) if positive == 1 else _div(c.tn, c.tn + c.fn)


def recall_from(c: Confusion, positive: int = 1) -> float:
    return _div(c.tp, c.tp + c.fn) if positive == 1 else _div(c.tn, c.tn + c.fp)


def f1_from(c: Confusion, positive: int = 1) -> float:
    """F1 of one class, 2 tp / (2 tp + fp + fn) for that class; 0 when the denominator is 0."""
    if positive == 1:
        return _div(2 * c.tp, 2 * c.tp + c.fp + c.fn)
    return _div(2 * c.tn, 2 * c.tn + c.fn + c.fp)


def macro_f1_from(c: Confusion) -> float:
    """Unweighted mean of the F1 of the classes that occur in labels or predictions (sklearn's macro average over
    its label set); 0 when no row is labelled."""
    present = []
    if c.tn + c.fn + c.fp > 0:  # class 0 appears as a label (tn + fp) or a prediction (tn + fn)
        present.append(f1_from(c, 0))
    if c.tp + c.fp + c.fn > 0:
        present.append(f1_from(c, 1))
    return float(np.mean(present)) if present else 0.0


def from_confusion(c: Confusion) -> dict:
    """{"mcc", "f1" (macro), "f1_tr", "f1_nte", "precision", "recall" (class TR), "accuracy", "n"}."""
    return {"mcc": mcc_from(c), "f1": macro_f1_from(c), "f1_tr": f1_from(c, 1), "f1_nte": f1_from(c, 0),
            "precision": precision_from(c), "recall": recall_from(c), "accuracy": _div(c.tp + c.tn, c.n),
            "n": c.n}


def mcc(labels, preds) -> float:
    """MCC over labelled rows (labels >= 0)."""
    return mcc_from(confusion(labels, preds))


def macro_f1(labels, preds) -> float:
    """Macro-average F1 over labelled rows."""
    return macro_f1_from(confusion(labels, preds))


def precision(labels, preds, positive: int = 1) -> float:
    return precision_from(confusion(labels, preds), positive)


def recall(labels, preds, positive: int = 1) -> float:
    return recall_from(confusion(labels, preds), positive)


def classification_metrics(labels, preds) -> dict:
    """`from_confusion(confusion(labels, preds))`."""
    return from_confusion(confusion(labels, preds))


__all__ = ["Confusion", "confusion", "mcc_from", "precision_from", "recall_from", "f1_from", "macro_f1_from",
           "from_confusion", "mcc", "macro_f1", "precision", "recall", "classification_metrics"]
