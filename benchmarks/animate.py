"""Retargeted animation on real meshes: the torso's turns against the clip's, flips from
frame to frame, and torn skin.

    python benchmarks/animate.py [--data ../shared/data/realval] [--motions ../shared/data/motions]
                                 [--clips cmu_mb_02_01_walk,mh_pose_fight01,cmu_mb_05_06_dance_pirouettes]

Each realval mesh (as it is: upright, its own units) is rigged, then each clip (a walk,
a MakeHuman pose, an acrobatic clip) baked onto it with `scanrig animate`, and the GLB
read back (the numpy skinning of animate.posed_vertices, which matched Blender's
evaluated mesh to 0.0000 m). Per mesh and clip, over every frame:
- chest: the posed rig's shoulder line turned from its hip line, about the up axis,
  against the clip's own (degrees, the largest difference);
- neck and head: their turn about the up axis relative to the chest, against the
  clip's own rotations (degrees);
- flips: the largest change of the chest's, neck's or head's turn relative to the
  hips from one frame to the next beyond the clip's own change (degrees);
- torn skin: the largest share of the mesh's edges stretched over 2x in one frame (of
  up to 40 evenly spaced frames).
Targets (the animation issue): turns within 10 deg, no flips, at most 0.1 % of edges
over 2x.
"""
import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
from scanrig.animate import (animate, load_rig_glb, posed_vertices, rest_edges, retarget, upright_clip,  # noqa: E402
                             upright_rest)
from scanrig.pipeline import rig  # noqa: E402
from scanrig.skeleton import JOINT_INDEX as J, PARENTS  # noqa: E402


def _twist(matrices):
    q = Rotation.from_matrix(matrices.reshape(-1, 3, 3)).as_quat()
    return np.degrees(2 * np.arctan2(q[:, 1], q[:, 3]))


def _wrapped(degrees):
    return (np.asarray(degrees) + 180) % 360 - 180


def _line_turn(x):
    shoulders, hips = x[:, J["l_shoulder"]] - x[:, J["r_shoulder"]], x[:, J["l_hip"]] - x[:, J["r_hip"]]
    return np.degrees(np.arctan2(shoulders[:, 2], shoulders[:, 0]) - np.arctan2(hips[:, 2], hips[:, 0]))


def turns(rig_file, motion):
    """(chest, neck and head, flips) in degrees, as animate would retarget the clip."""
    clip_turns, positions = upright_clip(motion)
    rest = upright_rest(rig_file)[1]
    world = retarget(rest, positions, clip_turns)
    posed = np.zeros_like(positions)
    for k, parent in enumerate(PARENTS):
        posed[:, k] = positions[:, 0] if parent < 0 else \
            posed[:, parent] + np.einsum("fij,j->fi", world[:, parent], rest[k] - rest[parent])
    chest = np.abs(_wrapped(_line_turn(posed) - _line_turn(positions))).max()
    head = 0.0
    for name in ("neck", "head"):
        ours = _twist(np.swapaxes(world[:, J["chest"]], -1, -2) @ world[:, J[name]])
        theirs = _twist(np.swapaxes(clip_turns[:, J["chest"]], -1, -2) @ clip_turns[:, J[name]])
        head = max(head, np.abs(_wrapped(ours - theirs)).max())
    flips = 0.0  # a step of the rig's turn from frame to frame beyond the clip's own step
    for name in ("chest", "neck", "head"):
        ours = np.diff(_twist(np.swapaxes(world[:, 0], -1, -2) @ world[:, J[name]]))
        theirs = np.diff(_twist(np.swapaxes(clip_turns[:, 0], -1, -2) @ clip_turns[:, J[name]]))
        flips = max(flips, np.abs(_wrapped(ours - theirs)).max(initial=0))
    return chest, head, flips


def torn(path, frames_wanted=40) -> float:
    rig_file = load_rig_glb(path)
    edges, before, _ = rest_edges(rig_file)
    count = rig_file.document.accessors[rig_file.document.animations[0].samplers[0].input].count
    worst = 0.0
    for frame in np.unique(np.linspace(0, count - 1, frames_wanted).astype(int)):
        posed = posed_vertices(rig_file, frame)
        after = np.linalg.norm(posed[edges[:, 0]] - posed[edges[:, 1]], axis=1)
        worst = max(worst, float(np.mean(after > 2 * np.maximum(before, 1e-12))))
    return worst


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "realval"))
    parser.add_argument("--motions", default=str(ROOT.parent / "shared" / "data" / "motions"))
    parser.add_argument("--clips", default="cmu_mb_02_01_walk,mh_pose_fight01,cmu_mb_05_06_dance_pirouettes")
    args = parser.parse_args()
    clips = [Path(args.motions) / f"{c}.bvh" for c in args.clips.split(",")]
    meshes = sorted(Path(args.data).glob("*/rest.ply"))
    if not meshes or not all(c.exists() for c in clips):
        raise SystemExit(f"benchmarks/animate.py: no */rest.ply in {args.data}, or a clip missing from {args.motions}")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}")
    print(f"data: {len(meshes)} meshes of {args.data} x {len(clips)} clips ({', '.join(c.stem for c in clips)})")
    rows, start = [], time.perf_counter()
    with tempfile.TemporaryDirectory() as folder:
        for mesh in meshes:
            rig_path = rig(mesh).save(Path(folder) / f"{mesh.parent.name}.rig.glb")
            rig_file = load_rig_glb(rig_path)
            for clip in clips:
                out = Path(folder) / f"{mesh.parent.name}.{clip.stem}.glb"
                animate(rig_path, clip, out)
                rows.append((mesh.parent.name, clip.stem, *turns(rig_file, clip), torn(out)))
    print("\n| mesh | clip | chest deg | neck, head deg | flip deg | edges over 2x % |\n|---|---|---:|---:|---:|---:|")
    for name, clip, chest, head, flips, tear in rows:
        print(f"| {name} | {clip} | {chest:.1f} | {head:.1f} | {flips:.1f} | {100 * tear:.3f} |")
    print("\n| clip | chest deg, max | neck, head deg, max | flip deg, max | edges over 2x %, median | max |"
          "\n|---|---:|---:|---:|---:|---:|")
    for clip in clips:
        part = np.array([r[2:] for r in rows if r[1] == clip.stem])
        print(f"| {clip.stem} | {part[:, 0].max():.1f} | {part[:, 1].max():.1f} | {part[:, 2].max():.1f} | "
              f"{100 * np.median(part[:, 3]):.3f} | {100 * part[:, 3].max():.3f} |")
    print(f"\n{len(rows)} animations in {time.perf_counter() - start:.0f} s; targets: turns <= 10 deg, "
          "no flips, edges over 2x <= 0.1 %")


if __name__ == "__main__":
    main()
