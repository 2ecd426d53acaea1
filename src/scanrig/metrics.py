"""Joint and orientation metrics, exactly as DESIGN.md section 5 defines them.

The one place for metrics: every benchmark and report imports them from here.
Positions are metres. A predicted joint that is missing is a row of NaN: it matches
nothing, and it counts as a miss wherever a metric counts joints.
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

RADIUS_M = 0.05  # the 5 cm of precision, recall, IoU and PCK


def _pairwise(pred, true):
    """(p, g) float distances between the present predicted joints and the true ones."""
    pred = np.asarray(pred, float)
    true = np.asarray(true, float)
    present = np.isfinite(pred).all(axis=1)
    return np.linalg.norm(pred[present][:, None] - true[None], axis=2)


def cd_j2j(pred, true, height: float) -> float:
    """Symmetric Chamfer distance between the joint sets, in % of the body height.

    pred : (n, 3), true : (m, 3) float, metres; height : float, metres
    The mean over P of the distance to the nearest G and the mean over G of the
    nearest P, averaged, divided by the height, times 100 (RigNet, the paper).
    """
    if height <= 0:
        raise ValueError(f"height must be > 0, got {height}")
    d = _pairwise(pred, true)
    if d.shape[0] == 0:
        return float("inf")
    return float(100.0 * 0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean()) / height)


def precision_recall(pred, true, radius: float = RADIUS_M) -> tuple:
    """(precision, recall) in [0, 1]: the share of predicted joints with a true joint within
    `radius`, and of true joints with a predicted one within it. Missing predictions
    lower the recall, not the precision."""
    d = _pairwise(pred, true)
    if d.shape[0] == 0:
        return 0.0, 0.0
    return float((d.min(axis=1) <= radius).mean()), float((d.min(axis=0) <= radius).mean())


def hungarian_iou(pred, true, radius: float = RADIUS_M) -> float:
    """One-to-one matching of P and G (Hungarian, on distance); matched pairs within
    `radius`, divided by |G|."""
    d = _pairwise(pred, true)
    if d.shape[0] == 0:
        return 0.0
    rows, cols = linear_sum_assignment(d)
    return float((d[rows, cols] <= radius).sum() / len(np.asarray(true)))


def joint_errors(pred, true) -> np.ndarray:
    """(n,) float: distance of each joint to the true joint of the same name (inf if missing)."""
    error = np.linalg.norm(np.asarray(pred, float) - np.asarray(true, float), axis=1)
    return np.where(np.isfinite(error), error, np.inf)


def pck(pred, true, radius: float = RADIUS_M) -> float:
    """Share of joints whose prediction of the same name is within `radius`."""
    return float((joint_errors(pred, true) <= radius).mean())


def angle_deg(a, b) -> float:
    """Angle in degrees between two direction vectors (orientation errors)."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def body_height(vertices, up) -> float:
    """The body's height: its extent along the up vector (metres in, metres out)."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    along = np.asarray(vertices, float) @ up
    return float(along.max() - along.min())
