"""Torn skin when real rigged meshes are posed: the realval meshes, rigged and posed.

    python benchmarks/tearing.py [--data ../shared/data/realval] [--motions ../shared/data/motions]
                                 [--true-joints]

Each mesh is rigged as `scanrig rig` does, written as a GLB and posed by the first frame
of each MakeHuman pose clip (fight, sit, run, gym) with `scanrig animate`'s retargeting
and a glTF viewer's linear blend skinning. An edge is torn when the pose makes it more
than 3 times its rest length and over 1 cm longer: skin that follows the wrong joint
(a thumb left with the upper arm, a nose with the chest). --true-joints skins with the
mesh's true joints instead of the found ones, to tell the skin's share from the
joints'. Prints each mesh's torn edges per pose, the joint pairs most torn edges join
(each end's main joint) and the total.
"""
import argparse
import collections
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
import scanrig  # noqa: E402
from scanrig import animate  # noqa: E402
from scanrig.export.glb import write_glb  # noqa: E402
from scanrig.skeleton import JOINT_NAMES  # noqa: E402

POSES = ("mh_pose_fight01", "mh_pose_sit01", "mh_pose_run01", "mh_pose_gym01")


def torn_edges(rig_glb: Path, posed_glb: Path, motion: Path):
    """The pose's torn edges (e, 2) and each vertex's main joint."""
    animate.animate(rig_glb, motion, posed_glb)
    rig = animate.load_rig_glb(posed_glb)
    edges, before, main = animate.rest_edges(rig)
    posed = animate.posed_vertices(rig, 0)
    after = np.linalg.norm(posed[edges[:, 0]] - posed[edges[:, 1]], axis=1)
    return edges[after > 3 * before + 0.01], main


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "realval"))
    parser.add_argument("--motions", default=str(ROOT.parent / "shared" / "data" / "motions"))
    parser.add_argument("--true-joints", action="store_true")
    args = parser.parse_args()
    total, pairs = 0, collections.Counter()
    meshes = sorted(Path(args.data).glob("*/rest.ply"))
    with tempfile.TemporaryDirectory() as scratch:
        for mesh in meshes:
            rig = scanrig.rig(str(mesh))
            if args.true_joints:
                truth = json.loads((mesh.parent / "rest_joints.json").read_text())["joints21"]
                rig = rig.with_joints({name: truth[name] for name in JOINT_NAMES})
            rig_glb = Path(scratch) / "rig.glb"
            write_glb(rig, rig_glb)
            counts = []
            for pose in POSES:
                torn, main_joint = torn_edges(rig_glb, Path(scratch) / "posed.glb", Path(args.motions) / f"{pose}.bvh")
                counts.append(len(torn))
                pairs.update(tuple(sorted(JOINT_NAMES[k] for k in main_joint[edge])) for edge in torn)
            total += sum(counts)
            print(f"{mesh.parent.name}: torn edges {counts}", flush=True)
    print("most torn edges join:", ", ".join(f"{a}-{b} {n}" for (a, b), n in pairs.most_common(10)))
    print(f"{len(meshes)} meshes x {len(POSES)} poses: {total} torn edges"
          f"{' (true joints)' if args.true_joints else ''}")


if __name__ == "__main__":
    main()
