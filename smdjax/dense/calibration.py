"""Calibrated keypoint confidence: the probability that a matched keypoint is right.

A dense match carries raw signals: the best-match cosine ``score``, the cycle error (match
forward and back) and, for the displacement placement, the ``spread`` of its neighbourhood's
displacements, and whether the keypoint was hidden in the source. :func:`fit_calibration` fits a
logistic model ``p = sigmoid(b + w . features)`` of "the keypoint lies within 5% of the target's
bounding-box diagonal" to development data (never the held-out seeds) and picks the confidence
threshold above which matches are precise enough to anchor the tracker
(:data:`TARGET_PRECISION`). The result is stored in the checkpoint's ``model.json`` metadata
(``calibration``) and read by :func:`calibrated_confidence`; a model without one reports the
clipped score (uncalibrated).
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: Precision (share within 5% of the diagonal) that the anchor threshold must reach on the fit data.
TARGET_PRECISION = 0.9
FEATURES = ("score", "cycle_error/diagonal", "spread/diagonal", "hidden")


@dataclasses.dataclass(frozen=True)
class Calibration:
    """Logistic calibration of keypoint matches (hashable: attached to a loaded model).

    Attributes:
      weights: one per :data:`FEATURES`; bias: intercept; threshold: confidence at and above which
      a match may anchor (precision >= ``precision`` on the fit data); precision: that precision.
    """

    weights: tuple[float, ...]
    bias: float
    threshold: float
    precision: float

    def to_dict(self) -> dict:
        return {"features": list(FEATURES), **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, d: dict) -> Calibration:
        if tuple(d.get("features", ())) != FEATURES:
            raise ValueError(f"calibration features {d.get('features')} differ from {FEATURES}")
        weights = tuple(float(w) for w in d["weights"])
        return cls(weights, float(d["bias"]), float(d["threshold"]), float(d["precision"]))


def features(score, cycle_error, spread, hidden, diagonal: float) -> np.ndarray:
    """``(K, 4)`` calibration features (see :data:`FEATURES`)."""
    diag = max(float(diagonal), 1e-9)
    return np.stack(
        [np.asarray(score, np.float64), np.asarray(cycle_error) / diag, np.asarray(spread) / diag,
         np.asarray(hidden, np.float64)], axis=1,
    )  # fmt: skip


def _sigmoid(z):
    return 1.0 / (1.0 + np.exp(-np.clip(z, -40, 40)))


def fit_calibration(x: np.ndarray, correct: np.ndarray, iterations: int = 50, ridge: float = 1e-3) -> Calibration:
    """Fit the logistic model on features ``x (K, 4)`` and labels ``correct (K,)`` (Newton steps)."""
    a = np.concatenate([np.ones((x.shape[0], 1)), x], axis=1)
    y = np.asarray(correct, np.float64)
    w = np.zeros(a.shape[1])
    for _ in range(iterations):
        p = _sigmoid(a @ w)
        g = a.T @ (p - y) + ridge * w
        h = (a * (p * (1 - p))[:, None]).T @ a + ridge * np.eye(a.shape[1])
        w = w - np.linalg.solve(h, g)
    p = _sigmoid(a @ w)
    order = np.argsort(-p)
    prec = np.cumsum(y[order]) / np.arange(1, y.size + 1)
    ok = np.flatnonzero(prec >= TARGET_PRECISION)
    k = ok[-1] if ok.size else 0
    return Calibration(tuple(w[1:].tolist()), float(w[0]), float(p[order][k]), float(prec[k]))


def reliability_table(confidence: np.ndarray, correct: np.ndarray, edges=(0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0)):
    """``[{"bin": [lo, hi], "count": n, "precision": share correct, "mean_confidence": c}]`` per bin."""
    rows = []
    confidence, correct = np.asarray(confidence), np.asarray(correct, bool)
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (confidence >= lo) & ((confidence < hi) | (hi >= 1.0))
        rows.append({
            "bin": [lo, hi], "count": int(sel.sum()),
            "precision": float(correct[sel].mean()) if sel.any() else float("nan"),
            "mean_confidence": float(confidence[sel].mean()) if sel.any() else float("nan"),
        })  # fmt: skip
    return rows


def calibrated_confidence(model, score, cycle_error, spread, hidden, diagonal):
    """``(confidence (K,), low_confidence (K,))`` of a calibrated model, ``None`` for an uncalibrated one."""
    cal = getattr(model, "calibration", None)
    if cal is None:
        return None
    x = features(score, cycle_error, spread, hidden, diagonal)
    p = _sigmoid(cal.bias + x @ np.asarray(cal.weights))
    return p.astype(np.float32), p < cal.threshold
