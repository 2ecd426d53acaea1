"""Write the skin's per-part caps (skin.SkinOptions' part_size_cap, reach_cap and
reach_size_cap; the shipped ones are src/scanrig/weights/skin_caps.json) from a
synthetic dataset's train split, with the true labels and joints: for each body part,
the 99th percentile over the scans of its spheres' median size (distance to the
part's bones plus radius) and of its reach (skin.part_reach), each over the mean bone
length, and of its reach over that median size. The reach depends on part_size_cap
(a part's reach counts the spheres that fit it): it is computed with the shipped one,
so write that first.

    python tools/part_sizes.py --data DIR [--percentile 99] [--out src/scanrig/weights/skin_caps.json]
"""
import argparse
import json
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
    parser.add_argument("--out", help="the caps file to write (JSON)")
    args = parser.parse_args()
    keys = ("units", "joints", "interior_centers_m", "interior_radii_m", "labels")
    sizes_of, reaches, per_size = [], [], []
    uncapped = np.full(N_JOINTS, np.inf)
    options = skin.SkinOptions(reach_cap=uncapped, reach_size_cap=uncapped)  # the reach as it is, not as capped
    for path in sorted((Path(args.data) / "samples").glob("*.npz")):
        if split_of(int(path.stem)) != "train":
            continue
        s = load_sample(path, keys)
        joints = s["joints"].astype(np.float64) * UNIT_SCALE[s["units"]]
        centers, radii = s["interior_centers_m"].astype(np.float64), s["interior_radii_m"].astype(np.float64)
        labels = s["labels"].astype(np.int64)
        gap = bone_distances(centers, joints)[0]
        sizes, _ = skin.part_sizes(gap, radii, labels, joints, options)
        size = sizes[np.arange(len(labels)), labels]
        medians = [np.median(size[labels == k]) if (labels == k).any() else np.nan for k in range(N_JOINTS)]
        bone = skin._mean_bone_length(joints)
        sizes_of.append(np.array(medians) / bone)
        labels = skin.plausible_labels(centers, radii, labels, joints, options=options)
        deformer = skin.sphere_deformers(centers, labels, joints)
        reach = skin.part_reach(centers, radii, labels, deformer, joints, options)
        reaches.append(reach / bone)
        size = skin.part_sizes(gap, radii, labels, joints, options)[0]
        per_size.append(reach / skin.part_medians(size[np.arange(len(labels)), labels], labels, options))
    print(f"# {len(sizes_of)} train scans of {args.data}, percentile {args.percentile:g}")
    caps = {"format": "scanrig.skin_caps/1",
            "made_by": f"python tools/part_sizes.py --data {args.data} --percentile {args.percentile:g}",
            "joints": list(JOINT_NAMES)}
    for name, ratios in (("part_size_cap", sizes_of), ("reach_cap", reaches), ("reach_size_cap", per_size)):
        ratios = np.array(ratios)
        finite = ~np.isinf(ratios).any(axis=0)  # the root's reach is infinite
        cap = np.full(N_JOINTS, np.inf)
        cap[finite] = np.nanpercentile(ratios[:, finite], args.percentile, axis=0)
        caps[name] = [None if np.isinf(c) else round(float(c), 3) for c in cap]
        print(f"{name}: " + ", ".join(f"{joint} {c:.3f}" for joint, c in zip(JOINT_NAMES, cap)))
    if args.out:
        Path(args.out).write_text(json.dumps(caps, indent=1) + "\n")

if __name__ == "__main__":
    main()
