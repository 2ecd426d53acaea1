"""A gallery PNG of a synthetic dataset: random samples, front and side, skeleton drawn.

People look before they read: this is how one checks that the samples look like
scans (clothes, holes, floors and all) and that the ground truth sits where it should.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..skeleton import JOINT_NAMES, PARENTS
from .dataset import load_sample


def render_gallery(folder, png, count: int = 24, seed: int = 0, columns: int = 6) -> list:
    """Draw `count` random samples of the dataset in `folder` into `png`; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = sorted((Path(folder) / "samples").glob("*.npz"))
    if not paths:
        raise FileNotFoundError(f"no samples in {folder}")
    rng = np.random.default_rng(seed)
    chosen = [paths[i] for i in sorted(rng.choice(len(paths), min(count, len(paths)), replace=False))]
    rows = int(np.ceil(len(chosen) / columns))
    figure, axes = plt.subplots(rows, 2 * columns, figsize=(2.0 * 2 * columns, 3.6 * rows))
    axes = np.atleast_2d(axes)
    for ax in axes.ravel():
        ax.axis("off")
    for k, path in enumerate(chosen):
        sample = load_sample(path)
        scale = {"m": 1.0, "cm": 0.01, "mm": 0.001}[sample["units"]]
        # back to the upright body frame for viewing: x left, y up, z facing
        rotation = sample["rotation"].astype(float)
        shift = sample["translation_m"].astype(float)
        points = (sample["vertices"].astype(float) * scale - shift) @ rotation
        joints = (sample["joints"].astype(float) * scale - shift) @ rotation
        body = sample["is_body"]
        keep = rng.choice(len(points), min(len(points), 6000), replace=False)
        # front: seen from +z, the character's left (+x) on the right; side: facing right
        for view, (u, w) in enumerate(((0, 2), (2, 0))):
            ax = axes[k // columns, 2 * (k % columns) + view]
            p = points[keep]
            colour = np.where(body[keep], 0.55, 0.85)
            order = np.argsort(p[:, w])  # far points first, near ones drawn over them
            ax.scatter(p[order, u], p[order, 1], s=0.4, c=colour[order], cmap="gray", vmin=0, vmax=1)
            jh = joints[:, u]
            for child, parent in enumerate(PARENTS):
                if parent >= 0:
                    side = JOINT_NAMES[child][:2]
                    ax.plot([jh[child], jh[parent]], [joints[child, 1], joints[parent, 1]], lw=1.2,
                            c={"l_": "tab:blue", "r_": "tab:red"}.get(side, "tab:green"))
            ax.scatter(jh, joints[:, 1], s=4, c="k", zorder=3)
            ax.set_aspect("equal")
            ax.axis("off")
            if view == 0:
                meta = sample["meta"]
                ax.set_title(f"{path.stem} {meta['pose'][:22]}\n{','.join(meta['damage'])[:40]}", fontsize=6)
    figure.suptitle("scanrig synth: front (character's left, blue, on the right) and side (facing right) views", fontsize=9)
    figure.tight_layout()
    Path(png).parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(png, dpi=110)
    plt.close(figure)
    return chosen
