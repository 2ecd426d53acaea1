"""Benchmark of the orientation stage: up and facing errors, and inference time.

    python benchmarks/orient.py --data DIR [--weights src/scanrig/weights/orient.pt]
                                [--rotations 7] [--realval-rotations 10] [--seed 0]

Synthetic: the test split of a `scanrig synth` dataset (index % 20 == 0), each interior
cloud under --rotations extra uniform SO(3) rotations. Real: the 20 meshes of
../shared/data/realval, each under --realval-rotations seeded SO(3) rotations with scan
damage (the data engine's damage operations), through load + interior + orientation.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
from scanrig import interior_cloud, load_scan  # noqa: E402
from scanrig.metrics import angle_deg  # noqa: E402
from scanrig.orient import WEIGHTS, OrientationModel, estimate_orientation  # noqa: E402
from scanrig.skeleton import JOINT_NAMES  # noqa: E402
from scanrig.geometry import random_rotation  # noqa: E402
from scanrig.train import load_clouds  # noqa: E402

REALVAL = ROOT.parent / "shared" / "data" / "realval"


def summary(up, facing, seconds=None) -> dict:
    up, facing = np.asarray(up), np.asarray(facing)
    out = {"n": len(up), "up_median": np.median(up), "up_p99": np.percentile(up, 99),
           "facing_median": np.median(facing), "facing_within_15": 100 * np.mean(facing <= 15),
           "facing_within_20": 100 * np.mean(facing <= 20), "flips_over_90": int(np.sum(facing > 90))}
    if seconds is not None:
        out["ms_median"] = 1000 * np.median(seconds)
    return out


def synthetic(model, data, rotations, seed):
    rng = np.random.default_rng(seed)
    up_err, facing_err, seconds = [], [], []
    for centers, radii, up, facing in load_clouds(data, "test"):
        for _ in range(rotations):
            rotation = random_rotation(rng)
            cloud = type("Cloud", (), {"centers": centers @ rotation.T, "radii": radii})
            start = time.perf_counter()
            o = estimate_orientation(cloud, model=model)
            seconds.append(time.perf_counter() - start)
            up_err.append(angle_deg(o.up, rotation @ up))
            facing_err.append(angle_deg(o.facing, rotation @ facing))
    return summary(up_err, facing_err, seconds)


def realval(model, rotations, seed):
    from scanrig.synth.damage import damage_scan

    up_err, facing_err = [], []
    for k, folder in enumerate(sorted(p for p in REALVAL.glob("*") if (p / "rest.ply").exists())):
        mesh = trimesh.load(folder / "rest.ply", process=False)
        joints = json.loads((folder / "rest_joints.json").read_text())["joints21"]
        joints = np.array([joints[n] for n in JOINT_NAMES])
        for r in range(rotations):
            rng = np.random.default_rng([seed, k, r])
            v, f, _, _ = damage_scan(np.asarray(mesh.vertices, float), np.asarray(mesh.faces), joints, rng)
            rotation = random_rotation(rng)
            scan = load_scan(((v @ rotation.T) * 1000.0, f))
            o = estimate_orientation(interior_cloud(scan), model=model)
            up_err.append(angle_deg(o.up, rotation[:, 1]))
            facing_err.append(angle_deg(o.facing, rotation[:, 2]))
    return summary(up_err, facing_err)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--weights", default=str(WEIGHTS))
    parser.add_argument("--rotations", type=int, default=7)
    parser.add_argument("--realval-rotations", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    model = OrientationModel.load(args.weights)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; weights {args.weights}; data {args.data}")
    rows = [("synthetic test split x SO(3)", synthetic(model, args.data, args.rotations, args.seed))]
    if REALVAL.is_dir():
        rows.append(("realval x SO(3), damaged", realval(model, args.realval_rotations, args.seed)))
    print("\n| set | n | up median (deg) | up p99 | facing median | facing <= 15 % | facing <= 20 % | flips > 90 | ms / scan |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, r in rows:
        ms = f"{r['ms_median']:.1f}" if "ms_median" in r else ""
        print(f"| {name} | {r['n']} | {r['up_median']:.2f} | {r['up_p99']:.2f} | {r['facing_median']:.2f} | "
              f"{r['facing_within_15']:.1f} | {r['facing_within_20']:.1f} | {r['flips_over_90']} | {ms} |")


if __name__ == "__main__":
    main()
