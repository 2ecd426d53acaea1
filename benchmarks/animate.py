"""Retargeted animation on real meshes, as our numpy skinning and as Blender plays it:
the torso's turns against the clip's, flips from frame to frame, torn skin, bones
against limbs, and the Khronos glTF Validator.

    python benchmarks/animate.py [--data ../shared/data/realval] [--motions ../shared/data/motions]
                                 [--clips cmu_mb_02_01_walk,mh_pose_fight01,cmu_mb_05_06_dance_pirouettes]
                                 [--blender] [--validate] [--limit N] [--artist]

Each realval mesh (as it is: upright, its own units) is rigged, then each clip (a walk,
a MakeHuman pose, an acrobatic clip) baked onto it with `scanrig animate`. Per mesh and
clip, at up to 40 of the clip's frames:
- chest: the posed rig's shoulder line turned from its hip line, about the up axis,
  against the clip's own (degrees, the largest difference);
- neck and head: their turn about the up axis relative to the chest, against the
  clip's own rotations (degrees);
- flips: the largest change of the chest's, neck's or head's turn relative to the
  hips from one frame to the next beyond the clip's own change (degrees);
- torn skin: the largest share of the mesh's edges stretched over 2x in one frame.
With --blender the same figures come from the mesh and bones Blender evaluated after
its default glTF import (tools/blender_check.py; Debian's `blender`), with the largest
angle between a bone and its limb in Blender, any object Blender scaled or turned,
and the action's frames against the scene's. --validate runs the glTF Validator
(tools/gltf) on every rig and animation. --artist also skins two anny bodies (the
data engine's, `pip install -e '.[synth]'`) at their true joints, with our weights
and with anny's own artist-made ones, and measures the torn skin of both on the same
clips: what linear blend skinning with an artist's weights gives.
Targets (the animation issue): turns within 10 deg, no flips, at most 0.1 % of edges
over 2x, bones within 5 deg of their limbs, 0 validator errors and warnings.
"""
import argparse
import json
import subprocess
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
from scanrig.animate import (animate, frame_step, load_rig_glb, posed_vertices, rest_edges, retarget,  # noqa: E402
                             upright_clip)
from scanrig.bvh import read_bvh  # noqa: E402
from scanrig.pipeline import rig  # noqa: E402
from scanrig.skeleton import JOINT_INDEX as J, JOINT_NAMES, PARENTS  # noqa: E402


def _twist(matrices):
    q = Rotation.from_matrix(matrices.reshape(-1, 3, 3)).as_quat()
    return np.degrees(2 * np.arctan2(q[:, 1], q[:, 3]))


def _wrapped(degrees):
    return (np.asarray(degrees) + 180) % 360 - 180


def _line_turn(x):
    shoulders, hips = x[:, J["l_shoulder"]] - x[:, J["r_shoulder"]], x[:, J["l_hip"]] - x[:, J["r_hip"]]
    return np.degrees(np.arctan2(shoulders[:, 2], shoulders[:, 0]) - np.arctan2(hips[:, 2], hips[:, 0]))


def baked(path):
    """A clip's rotations, joints and rest pose, upright, at the frames animate bakes."""
    motion = read_bvh(path)
    return upright_clip(motion, frame_step(motion))


def compare(heads, turns, keys, clip):
    """(chest, neck and head, flips) in degrees: the posed rig's joints (n, 21, 3) and
    their turns from rest (n, 21, 3, 3), upright, at the clip's frames `keys` (n,);
    clip: baked(BVH)."""
    clip_turns, positions = clip[0][keys], clip[1][keys]
    chest = np.abs(_wrapped(_line_turn(heads) - _line_turn(positions))).max()
    head = 0.0
    for name in ("neck", "head"):
        ours = _twist(np.swapaxes(turns[:, J["chest"]], -1, -2) @ turns[:, J[name]])
        theirs = _twist(np.swapaxes(clip_turns[:, J["chest"]], -1, -2) @ clip_turns[:, J[name]])
        head = max(head, np.abs(_wrapped(ours - theirs)).max())
    flips = 0.0  # a step of the rig's turn from frame to frame beyond the clip's own step
    for name in ("chest", "neck", "head"):
        ours = np.diff(_twist(np.swapaxes(turns[:, 0], -1, -2) @ turns[:, J[name]]))
        theirs = np.diff(_twist(np.swapaxes(clip_turns[:, 0], -1, -2) @ clip_turns[:, J[name]]))
        flips = max(flips, np.abs(_wrapped(ours - theirs)).max(initial=0))
    return chest, head, flips


def ours(rig_file, out, clip, wanted=40):
    """(chest, neck and head, flips, torn) from our retargeting and numpy skinning."""
    clip_turns, positions, clip_rest = clip
    rest = rig_file.upright_joints()
    world = retarget(rest, positions, clip_turns, clip_rest)
    posed = np.zeros_like(positions)
    for k, parent in enumerate(PARENTS):
        posed[:, k] = positions[:, 0] if parent < 0 else \
            posed[:, parent] + np.einsum("fij,j->fi", world[:, parent], rest[k] - rest[parent])
    keys = np.arange(len(positions))
    return (*compare(posed, world, keys, clip), torn(out, wanted))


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


BLENDER_CHECK = ROOT / "tools" / "blender_check.py"


def blender(path, folder, wanted=40) -> dict:
    """tools/blender_check.py's report on a GLB."""
    out = Path(folder) / (Path(path).stem + ".blender.json")
    subprocess.run(["blender", "-b", "--factory-startup", "--python-exit-code", "1", "--python", str(BLENDER_CHECK),
                    "--", str(path), str(out), str(wanted)], check=True, capture_output=True, timeout=600)
    return json.loads(out.read_text())


def in_blender(report, clip):
    """(chest, neck and head, flips, torn, bone-limb deg, objects moved, action frames,
    scene frames) from what Blender evaluated."""
    frames = report["frames"]
    keys = np.array([f["key"] for f in frames])
    heads = np.array([[f["heads"][n] for n in JOINT_NAMES] for f in frames])
    turns = np.array([[f["turns"][n] for n in JOINT_NAMES] for f in frames])
    moved = [name for name, o in report["objects"].items()
             if not np.allclose(o["scale"], 1, atol=1e-4) or o["rotation_deg"] > 1e-3]
    return (*compare(heads, turns, keys, clip), max(f["over_2x"] for f in frames),
            max(report["bone_limb_deg"].values()), moved, report["action_range"], report["frame_range"])


ANNY_BODIES = {"slim man": dict(gender=0.1, age=0.6, muscle=0.5, weight=0.5, height=0.5, proportions=0.5),
               "heavy woman": dict(gender=0.9, age=0.6, muscle=0.5, weight=0.8, height=0.5, proportions=0.5)}


def artist(clips, folder):
    """Rows (weights, body, clip, torn) for the anny bodies of ANNY_BODIES at their true
    joints, skinned by us and by anny's artist-made weights."""
    import dataclasses

    from scanrig.synth.body import rest_body, rig_joints

    rows = []
    for name, phenotype in ANNY_BODIES.items():
        body = rest_body(phenotype)
        ours_rig = rig((body.vertices, body.faces)).with_joints(dict(zip(JOINT_NAMES, rig_joints(body.joints()))))
        assert len(ours_rig.scan.vertices) == len(body.vertices)  # anny's mesh is clean: the loader keeps it
        theirs = dataclasses.replace(ours_rig, weights=body.joint_weights())
        for weights, skinned in (("ours", ours_rig), ("anny", theirs)):
            path = skinned.save(Path(folder) / f"anny.{weights}.rig.glb")
            for clip in clips:
                out = Path(folder) / f"anny.{weights}.{clip.stem}.glb"
                animate(path, clip, out)
                rows.append((weights, name, clip.stem, torn(out)))
    return rows


def validate(path) -> tuple[int, int]:
    """(errors, warnings) of the Khronos glTF Validator (tools/gltf, after `npm ci` there)."""
    out = subprocess.run(["node", str(ROOT / "tools" / "gltf" / "validate.mjs"), str(path)], capture_output=True,
                         text=True, check=True)
    issues = json.loads(out.stdout)["issues"]
    return issues["numErrors"], issues["numWarnings"]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "realval"))
    parser.add_argument("--motions", default=str(ROOT.parent / "shared" / "data" / "motions"))
    parser.add_argument("--clips", default="cmu_mb_02_01_walk,mh_pose_fight01,cmu_mb_05_06_dance_pirouettes")
    parser.add_argument("--blender", action="store_true", help="also measure what Blender plays")
    parser.add_argument("--validate", action="store_true", help="also run the glTF Validator on every file")
    parser.add_argument("--limit", type=int, help="the first N meshes only")
    parser.add_argument("--artist", action="store_true", help="also anny bodies with anny's own weights")
    args = parser.parse_args()
    clips = [Path(args.motions) / f"{c}.bvh" for c in args.clips.split(",")]
    found = sorted(Path(args.data).glob("*/rest.ply"))
    meshes = found[: args.limit]  # --limit 0 --artist: the anny bodies alone
    if not found or not all(c.exists() for c in clips):
        raise SystemExit(f"benchmarks/animate.py: no */rest.ply in {args.data}, or a clip missing from {args.motions}")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}")
    print(f"data: {len(meshes)} meshes of {args.data} x {len(clips)} clips ({', '.join(c.stem for c in clips)})")
    rows, checks, start = [], [], time.perf_counter()
    clips_baked = {clip: baked(clip) for clip in clips}
    with tempfile.TemporaryDirectory() as folder:
        for mesh in meshes:
            rig_path = rig(mesh).save(Path(folder) / f"{mesh.parent.name}.rig.glb")
            rig_file = load_rig_glb(rig_path)
            if args.validate:
                checks.append((rig_path.name, *validate(rig_path)))
            for clip in clips:
                out = Path(folder) / f"{mesh.parent.name}.{clip.stem}.glb"
                animate(rig_path, clip, out)
                rows.append(("ours", mesh.parent.name, clip.stem, *ours(rig_file, out, clips_baked[clip])))
                if args.blender:
                    report = in_blender(blender(out, folder), clips_baked[clip])
                    rows.append(("blender", mesh.parent.name, clip.stem, *report[:4]))
                    checks.append((out.name, *report[4:]))
                if args.validate:
                    checks.append((out.name, *validate(out)))
        artist_rows = artist(clips, folder) if args.artist else []
    print("\n| seen by | mesh | clip | chest deg | neck, head deg | flip deg | edges over 2x % |"
          "\n|---|---|---|---:|---:|---:|---:|")
    for by, name, clip, chest, head, flips, tear in rows:
        print(f"| {by} | {name} | {clip} | {chest:.1f} | {head:.1f} | {flips:.1f} | {100 * tear:.3f} |")
    print("\n| seen by | clip | chest deg, max | neck, head deg, max | flip deg, max | edges over 2x %, median | max |"
          "\n|---|---|---:|---:|---:|---:|---:|")
    for by in ("ours", "blender"):
        for clip in clips:
            part = np.array([r[3:] for r in rows if r[0] == by and r[2] == clip.stem])
            if len(part):
                print(f"| {by} | {clip.stem} | {part[:, 0].max():.1f} | {part[:, 1].max():.1f} | "
                      f"{part[:, 2].max():.1f} | {100 * np.median(part[:, 3]):.3f} | {100 * part[:, 3].max():.3f} |")
    if artist_rows:
        print("\n| anny body | clip | edges over 2x %, our weights | anny's weights |\n|---|---|---:|---:|")
        for name in ANNY_BODIES:
            for clip in clips:
                tears = {w: t for w, n, c, t in artist_rows if n == name and c == clip.stem}
                print(f"| {name} | {clip.stem} | {100 * tears['ours']:.3f} | {100 * tears['anny']:.3f} |")
    if args.blender:
        blend = [c for c in checks if len(c) == 5]
        print(f"\nBlender: bones against limbs up to {max(c[1] for c in blend):.2f} deg; "
              f"objects scaled or turned: {sorted({o for c in blend for o in c[2]}) or 'none'}; "
              f"action frames {min(c[3][0] for c in blend):.1f}-{max(c[3][1] for c in blend):.1f}, "
              f"scene frames {sorted({tuple(c[4]) for c in blend})}")
    if args.validate:
        valid = [c for c in checks if len(c) == 3]
        print(f"glTF Validator: {len(valid)} files, {sum(c[1] for c in valid)} errors, "
              f"{sum(c[2] for c in valid)} warnings")
    print(f"\n{len(meshes) * len(clips)} animations in {time.perf_counter() - start:.0f} s; targets: turns <= 10 deg, "
          "no flips, edges over 2x <= 0.1 %, bones within 5 deg of their limbs, 0 validator errors and warnings")


if __name__ == "__main__":
    main()
