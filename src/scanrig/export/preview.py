"""`<stem>.rig.png`: the scan seen from the front and from its left side, upright, with
the skeleton drawn over it (left side joints in blue, right in red)."""
from __future__ import annotations

import numpy as np

from ..io import atomic_write
from ..pipeline import LOW_CONFIDENCE
from ..skeleton import JOINT_NAMES, PARENTS

SIDE_COLOURS = {"l_": "#1f77b4", "r_": "#d62728"}


def _colour(name):
    return SIDE_COLOURS.get(name[:2], "#2ca02c")


def draw_skeleton(ax, joints2d, confidence=None, *, colour=None, style="-", label=None):
    """Bones as lines and joints as dots on a matplotlib axis; low-confidence joints
    are hollow."""
    for k, parent in enumerate(PARENTS):
        if parent >= 0:
            ax.plot(*joints2d[[parent, k]].T, style, color=colour or _colour(JOINT_NAMES[k]), lw=2,
                    label=label if label and k == 1 else None)
    for k, name in enumerate(JOINT_NAMES):
        weak = confidence is not None and confidence[k] < LOW_CONFIDENCE
        ax.scatter(*joints2d[k], s=18, zorder=3, edgecolors=colour or _colour(name),
                   facecolors="none" if weak else (colour or _colour(name)))


def write_preview(rig, path, truth=None, title=None):
    """Front and side views of a rig (in its canonical frame) to a PNG, atomically.

    truth : optional (21, 3) true joints in the input frame, drawn dashed in black.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = rig.frame.to_canonical(rig.scan.vertices)
    if len(points) > 30000:
        points = points[np.random.default_rng(0).choice(len(points), 30000, replace=False)]
    joints = rig.frame.to_canonical(rig.joints)
    true = rig.frame.to_canonical(truth) if truth is not None else None
    fig, axes = plt.subplots(1, 2, figsize=(8, 6))
    # front: seen from +Z, the body's left (+X) on the image's right; side: seen from
    # the body's left (+X), its front (+Z) on the image's left
    for ax, (a, b), name in zip(axes, ((0, 1), (2, 1)), ("front", "left side")):
        sign = 1 if name == "front" else -1
        ax.scatter(sign * points[:, a], points[:, b], s=0.3, c="#999999", alpha=0.4, linewidths=0)
        flat = np.column_stack([sign * joints[:, a], joints[:, b]])
        draw_skeleton(ax, flat, rig.confidence)
        if true is not None:
            draw_skeleton(ax, np.column_stack([sign * true[:, a], true[:, b]]), colour="black", style="--")
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=90)
    plt.close(fig)
