"""Benchmark of the data engine: throughput, ground-truth checks, and a gallery.

    python benchmarks/synth.py [--n 60] [--workers 2] [--seed 0] [--gallery docs/synth_gallery.png]

Makes a fresh dataset of --n samples with `scanrig synth`'s code (a LocalCluster of
--workers processes), prints the throughput (overall, and steady-state after the
first sample per worker), then checks the ground truth of every sample against its
undamaged body (regenerated from the same seed) and draws the gallery.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
from scanrig.geometry import WindingNumbers  # noqa: E402
from scanrig.skeleton import JOINT_INDEX, JOINT_NAMES, N_JOINTS, PARENTS  # noqa: E402
from scanrig.synth.dataset import load_sample, sample_path, synthesize  # noqa: E402
from scanrig.synth.gallery import render_gallery  # noqa: E402
from scanrig.synth.sample import DEFAULTS, clean_body  # noqa: E402
from scanrig.units import UNIT_SCALE  # noqa: E402

SURFACE_JOINTS = ("head", "l_toe", "r_toe")  # may sit just outside: within 2 cm
TORSO_PAIRS = (("l_hip", "r_hip"), ("l_shoulder", "r_shoulder"), ("l_clavicle", "r_clavicle"))
LIMB_PAIRS = (("l_elbow", "r_elbow"), ("l_hand", "r_hand"), ("l_knee", "r_knee"), ("l_ankle", "r_ankle"))


def check(sample, seed) -> dict:
    meta = sample["meta"]
    rng = np.random.default_rng([seed, meta["index"]])
    body, vertices, joints_body, _ = clean_body(rng, DEFAULTS)
    scale = UNIT_SCALE[sample["units"]]
    rotation, shift = sample["rotation"].astype(float), sample["translation_m"].astype(float)
    joints = (sample["joints"].astype(float) * scale - shift) @ rotation  # back to the body frame
    winding = WindingNumbers(vertices, body.faces)(joints)
    distance = _distance_to_surface(vertices, body.faces, joints)
    inside = winding > 0.5
    surface_ok = np.array([name in SURFACE_JOINTS for name in JOINT_NAMES]) & (distance < 0.02)
    up, facing = sample["up"].astype(float), sample["facing"].astype(float)
    left = np.cross(up, facing)
    placed = sample["joints"].astype(float)
    side = lambda a, b: float((placed[JOINT_INDEX[a]] - placed[JOINT_INDEX[b]]) @ left)  # noqa: E731
    rest = body.joints()
    bones = [(c, p) for c, p in enumerate(PARENTS) if p >= 0]
    length = lambda j: np.array([np.linalg.norm(j[c] - j[p]) for c, p in bones])  # noqa: E731
    bone_error = np.abs(length(sample["joints"].astype(float) * scale) - length(rest)).max()
    labels = np.bincount(sample["labels"], minlength=N_JOINTS)
    return {
        "joints_ok": bool((inside | surface_ok).all()),
        "outside": [JOINT_NAMES[i] for i in np.flatnonzero(~(inside | surface_ok))],
        "torso_left_ok": all(side(a, b) > 0 for a, b in TORSO_PAIRS),
        "limbs_left_share": float(np.mean([side(a, b) > 0 for a, b in LIMB_PAIRS])),
        "bone_error_mm": float(bone_error * 1000),
        "all_labels": bool((labels > 0).all()),
        "missing_labels": [JOINT_NAMES[i] for i in np.flatnonzero(labels == 0)],
    }


def _distance_to_surface(vertices, faces, points):
    from scanrig.interior import _face_samples
    from scipy.spatial import cKDTree

    samples = np.vstack([vertices, _face_samples(vertices, faces, 0.002)])
    return cKDTree(samples).query(points)[0]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=60)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="dataset folder (default: a temporary one)")
    parser.add_argument("--gallery", default=str(ROOT / "docs" / "synth_gallery.png"))
    args = parser.parse_args()
    out = Path(args.out or tempfile.mkdtemp(prefix="scanrig-synth-"))
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; dataset {out}, n={args.n}, "
          f"seed={args.seed}, workers={args.workers}")
    start = time.perf_counter()
    summary = synthesize(out, args.n, args.seed, workers=args.workers, progress=False)
    wall = time.perf_counter() - start
    stamps = sorted(sample_path(out, i).stat().st_mtime for i in range(args.n) if sample_path(out, i).exists())
    steady = (len(stamps) - args.workers) / max(stamps[-1] - stamps[args.workers - 1], 1e-9)
    print("\n| samples | made | failed | wall (s) | overall samples/s | steady samples/s |")
    print("|---:|---:|---:|---:|---:|---:|")
    print(f"| {args.n} | {summary['made']} | {len(summary['failed'])} | {wall:.1f} | "
          f"{summary['made'] / wall:.2f} | {steady:.2f} |")
    for index, reason in summary["failed"].items():
        print(f"failed {index}: {reason}")

    results, sizes = [], []
    for i in range(args.n):
        path = sample_path(out, i)
        if path.exists():
            sizes.append(path.stat().st_size)
            results.append(check(load_sample(path), args.seed))
    n = len(results)
    print("\nground truth checks (against each sample's undamaged body, regenerated from its seed)")
    print("| check | passed |")
    print("|---|---:|")
    print(f"| every joint inside the body (head, toes: within 2 cm of it) | {sum(r['joints_ok'] for r in results)}/{n} |")
    print(f"| hips, shoulders, clavicles: left joint on the body's left | {sum(r['torso_left_ok'] for r in results)}/{n} |")
    print(f"| elbows, hands, knees, ankles on their side (share of pairs) | {np.mean([r['limbs_left_share'] for r in results]):.3f} |")
    print(f"| bone lengths equal the undamaged body's within 1 mm | {sum(r['bone_error_mm'] < 1 for r in results)}/{n} "
          f"(max {max(r['bone_error_mm'] for r in results):.4f} mm) |")
    print(f"| all 21 part labels present in the interior cloud | {sum(r['all_labels'] for r in results)}/{n} |")
    outside = [name for r in results for name in r["outside"]]
    missing = [name for r in results for name in r["missing_labels"]]
    if outside:
        print("joints outside their body:", {k: outside.count(k) for k in sorted(set(outside))})
    if missing:
        print("labels missing:", {k: missing.count(k) for k in sorted(set(missing))})
    print(f"\nmean sample file: {np.mean(sizes) / 1e6:.2f} MB")
    chosen = render_gallery(out, args.gallery, count=24, seed=args.seed)
    print(f"gallery of {len(chosen)} samples: {args.gallery}")
    damage = [k for i in range(args.n) if sample_path(out, i).exists()
              for k in load_sample(sample_path(out, i))["meta"]["damage"]]
    print("damage operations used:", json.dumps({k: damage.count(k) for k in sorted(set(damage))}))


if __name__ == "__main__":
    main()
