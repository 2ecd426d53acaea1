"""Print skin.PART_SIZE_CAP, skin.REACH_CAP and skin.REACH_SIZE_CAP from a synthetic
dataset's train split, with the true labels and joints: for each body part, the 99th
percentile over the scans of its spheres' median size (distance to the part's bones
plus radius) and of its reach (skin.part_reach), each over the mean bone length, and
of its reach over that median size. The reach depends on PART_SIZE_CAP (a part's
reach counts the spheres that fit it): set that first.

    python tools/part_sizes.py --data DIR [--percentile 99]
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from scanrig import skin  # noqa: E402
from scanrig.skeleton import JOINT_NAMES, N_JOINTS, bone_distances  # noqa: E402
from scanrig.synth.dataset import load_sample, split_of  # noqa: E402
from scanrig.units import UNIT_SCALE  # noqa: E402


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", required=True)
    parser.add_argument("--percentile", type=float, default=99.0)
    args = parser.parse_args()
    keys = ("units", "joints", "interior_centers_m", "interior_radii_m", "labels")
    sizes_of, reaches, per_size = [], [], []
    skin.REACH_CAP = skin.REACH_SIZE_CAP = np.full(N_JOINTS, np.inf)  # the reach as it is, not as capped
    for path in sorted((Path(args.data) / "samples").glob("*.npz")):
        if split_of(int(path.stem)) != "train":
            continue
        s = load_sample(path, keys)
        joints = s["joints"].astype(np.float64) * UNIT_SCALE[s["units"]]
        centers, radii = s["interior_centers_m"].astype(np.float64), s["interior_radii_m"].astype(np.float64)
        labels = s["labels"].astype(np.int64)
        gap = bone_distances(centers, joints)[0]
        sizes, _ = skin.part_sizes(gap, radii, labels, joints)
        size = sizes[np.arange(len(labels)), labels]
        medians = [np.median(size[labels == k]) if (labels == k).any() else np.nan for k in range(N_JOINTS)]
        bone = skin._mean_bone_length(joints)
        sizes_of.append(np.array(medians) / bone)
        labels = skin.plausible_labels(centers, radii, labels, joints)
        deformer = skin.sphere_deformers(centers, labels, joints)
        reach = skin.part_reach(centers, radii, labels, deformer, joints)
        reaches.append(reach / bone)
        size = skin.part_sizes(gap, radii, labels, joints)[0]
        per_size.append(reach / skin.part_medians(size[np.arange(len(labels)), labels], labels))
    print(f"# {len(sizes_of)} train scans of {args.data}, percentile {args.percentile:g}")
    constants = (("PART_SIZE_CAP", sizes_of), ("REACH_CAP", reaches), ("REACH_SIZE_CAP", per_size))
    for constant, ratios in constants:
        ratios = np.array(ratios)
        finite = ~np.isinf(ratios).any(axis=0)  # the root's reach is infinite
        cap = np.full(N_JOINTS, np.inf)
        cap[finite] = np.nanpercentile(ratios[:, finite], args.percentile, axis=0)
        print(f"{constant} = np.array([" + ", ".join("np.inf" if np.isinf(c) else f"{c:.3f}" for c in cap) + "])")
        print("# " + ", ".join(f"{name} {c:.3f}" for name, c in zip(JOINT_NAMES, cap)))


if __name__ == "__main__":
    main()
