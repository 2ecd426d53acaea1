"""Print skin.PART_SIZE_CAP from a synthetic dataset's train split: for each body part,
the 99th percentile over the scans of its spheres' median size (distance to the part's
bones plus radius; the true labels and joints) over the mean bone length.

    python tools/part_sizes.py --data DIR [--percentile 99]
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from scanrig.skeleton import JOINT_NAMES, N_JOINTS, bone_distances  # noqa: E402
from scanrig.skin import _mean_bone_length, part_sizes  # noqa: E402
from scanrig.synth.dataset import load_sample, split_of  # noqa: E402
from scanrig.units import UNIT_SCALE  # noqa: E402


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", required=True)
    parser.add_argument("--percentile", type=float, default=99.0)
    args = parser.parse_args()
    keys = ("units", "joints", "interior_centers_m", "interior_radii_m", "labels")
    ratios = []
    for path in sorted((Path(args.data) / "samples").glob("*.npz")):
        if split_of(int(path.stem)) != "train":
            continue
        s = load_sample(path, keys)
        joints = s["joints"].astype(np.float64) * UNIT_SCALE[s["units"]]
        centers, labels = s["interior_centers_m"].astype(np.float64), s["labels"].astype(np.int64)
        sizes, _ = part_sizes(bone_distances(centers, joints)[0], s["interior_radii_m"], labels, joints)
        size = sizes[np.arange(len(labels)), labels]
        medians = [np.median(size[labels == k]) if (labels == k).any() else np.nan for k in range(N_JOINTS)]
        ratios.append(np.array(medians) / _mean_bone_length(joints))
    cap = np.nanpercentile(np.array(ratios), args.percentile, axis=0)
    print(f"# {len(ratios)} train scans of {args.data}, percentile {args.percentile:g}")
    print("PART_SIZE_CAP = np.array([" + ", ".join(f"{c:.3f}" for c in cap) + "])")
    print("# " + ", ".join(f"{name} {c:.3f}" for name, c in zip(JOINT_NAMES, cap)))


if __name__ == "__main__":
    main()
