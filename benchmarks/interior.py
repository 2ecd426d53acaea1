"""Benchmark of the interior point cloud: speed, memory, robustness, invariance.

    python benchmarks/interior.py [--runs 5] [--sizes 0,1,2,3]

Bodies: the committed anny body (tests/data/anny_body.ply, 26.7k faces), subdivided
1-3 times (midpoint, 4x faces each) to ~107k, ~427k and ~1.7M faces. Each size runs in
its own process, so the peak memory (max RSS of that process) is its own.
Prints the machine, then one table per measurement.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import igl
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
import scanrig  # noqa: E402
from scanrig.io import load_scan  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from bodies import BODY, body, damage  # noqa: E402


def robustness(intact: trimesh.Trimesh, cloud) -> dict:
    """Share of centres inside the intact body and radius error against it (mm)."""
    winding = igl.fast_winding_number(np.asarray(intact.vertices, float),
                                      np.asarray(intact.faces, np.int64), cloud.centers)
    squared, _, _ = igl.point_mesh_squared_distance(
        cloud.centers, np.asarray(intact.vertices, float), np.asarray(intact.faces, np.int64))
    error_mm = np.abs(np.sqrt(squared) - cloud.radii) * 1000
    return {"inside_pct": 100 * float(np.mean(winding > 0.5)),
            "radius_err_p95_mm": float(np.percentile(error_mm, 95)),
            "radius_err_median_mm": float(np.median(error_mm))}


def invariance(mesh: trimesh.Trimesh, cloud, seed: int) -> dict:
    """Rotate (uniform SO(3)), translate and rescale to mm; compare the centres."""
    rng = np.random.default_rng(seed)
    rotation = Rotation.random(random_state=seed).as_matrix()
    shift = rng.uniform(-2, 2, 3)
    moved = (mesh.vertices @ rotation.T + shift) * 1000.0
    scan = load_scan((moved, mesh.faces), units="auto")
    other = scanrig.interior_cloud(scan)
    back = (other.centers - shift) @ rotation  # other.centers are metres
    from scipy.spatial import cKDTree
    gap, _ = cKDTree(cloud.centers).query(back)
    return {"units": scan.units, "count": len(other), "count_change_pct":
            100 * abs(len(other) - len(cloud)) / len(cloud),
            "moved_max_mm": float(gap.max() * 1000), "moved_p99_mm": float(np.percentile(gap, 99) * 1000)}


def run_size(subdivisions: int, runs: int) -> dict:
    mesh = body(subdivisions)
    scan = load_scan(mesh)
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        cloud = scanrig.interior_cloud(scan)
        times.append(time.perf_counter() - start)
    again = scanrig.interior_cloud(scan)
    deterministic = bool(np.array_equal(again.centers, cloud.centers)
                         and np.array_equal(again.radii, cloud.radii))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result = {"faces": len(mesh.faces), "median_s": float(np.median(times)),
              "peak_rss_mb": peak_mb, "centres": len(cloud), "deterministic": deterministic}
    result["intact"] = robustness(mesh, cloud)
    damaged = damage(mesh, seed=subdivisions)
    start = time.perf_counter()
    damaged_cloud = scanrig.interior_cloud(load_scan(damaged))
    result["damaged_s"] = time.perf_counter() - start
    result["damaged"] = robustness(mesh, damaged_cloud)
    result["damaged"]["centres"] = len(damaged_cloud)
    result["invariance"] = invariance(mesh, cloud, seed=subdivisions)
    return result


def point_clouds() -> list:
    """The point-cloud inside test on 100k points sampled from the body, +-normals, damaged too."""
    mesh = body(0)
    rows = []
    for damaged in (False, True):
        points, face = trimesh.sample.sample_surface(mesh, 100_000, seed=0)
        normals = mesh.face_normals[face]
        if damaged:  # 2 mm noise and six holes of ~15 % of the points
            rng = np.random.default_rng(1)
            seeds = points[rng.choice(len(points), 6, replace=False)]
            gap = np.min(np.linalg.norm(points[:, None] - seeds[None], axis=2), axis=1)
            keep = gap > np.quantile(gap, 0.15)
            points = points[keep] + rng.normal(scale=0.002, size=(keep.sum(), 3))
            normals = normals[keep]
        for with_normals in (True, False):
            array = np.hstack([points, normals]) if with_normals else points
            start = time.perf_counter()
            cloud = scanrig.interior_cloud(load_scan(array))
            seconds = time.perf_counter() - start
            rows.append({"damaged": damaged, "normals": with_normals, "seconds": seconds,
                         "centres": len(cloud), **robustness(mesh, cloud)})
    return rows


REALVAL = ROOT.parent / "shared" / "data" / "realval"


def realval() -> list:
    """The 20 real meshes of ../shared/data/realval, each turned by a seeded SO(3)
    rotation and given in mm: time, count, and share of centres inside the mesh."""
    rows = []
    for folder in sorted(p for p in REALVAL.glob("*") if (p / "rest.ply").exists()):
        mesh = trimesh.load(folder / "rest.ply", process=False)
        rotation = Rotation.random(random_state=len(rows)).as_matrix()
        start = time.perf_counter()
        scan = load_scan(((mesh.vertices @ rotation.T) * 1000.0, mesh.faces))
        cloud = scanrig.interior_cloud(scan)
        seconds = time.perf_counter() - start
        upright = cloud.centers @ rotation
        winding = igl.fast_winding_number(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64), upright)
        rows.append({"name": folder.name, "faces": len(mesh.faces), "kept": len(scan.faces),
                     "watertight": bool(mesh.is_watertight), "seconds": seconds, "centres": len(cloud),
                     "inside_pct": 100 * float(np.mean(winding > 0.5))})
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--sizes", default="0,1,2,3", help="subdivision levels to run")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        work = {-1: point_clouds, -2: realval}.get(args.child, lambda: run_size(args.child, args.runs))
        print(json.dumps(work()))
        return
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}, body: {BODY.name}")
    rows = []
    for level in map(int, args.sizes.split(",")):
        out = subprocess.run([sys.executable, __file__, "--child", str(level), "--runs", str(args.runs)],
                             capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    out = subprocess.run([sys.executable, __file__, "--child", "-1"], capture_output=True, text=True, check=True)
    cloud_rows = json.loads(out.stdout.strip().splitlines()[-1])
    real_rows = []
    if REALVAL.is_dir():
        out = subprocess.run([sys.executable, __file__, "--child", "-2"], capture_output=True, text=True, check=True)
        real_rows = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"\n| faces | median of {args.runs} (s) | peak RSS (MB) | centres | deterministic |")
    print("|---:|---:|---:|---:|:---:|")
    for r in rows:
        print(f"| {r['faces']:,} | {r['median_s']:.3f} | {r['peak_rss_mb']:.0f} | {r['centres']} | {r['deterministic']} |")
    print("\nrobustness (against the intact body; damaged = 6 holes ~15 % of faces, 2 mm noise,"
          " 3 floating fragments, a shifted self-intersecting patch)")
    print("| faces | intact: inside % | intact: radius err p95 (mm) | damaged: inside % | "
          "damaged: radius err p95 (mm) | damaged: median (mm) | damaged centres | damaged time (s) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        i, d = r["intact"], r["damaged"]
        print(f"| {r['faces']:,} | {i['inside_pct']:.2f} | {i['radius_err_p95_mm']:.2f} | "
              f"{d['inside_pct']:.2f} | {d['radius_err_p95_mm']:.2f} | {d['radius_err_median_mm']:.2f} | "
              f"{d['centres']} | {r['damaged_s']:.3f} |")
    print("\ninvariance (uniform SO(3) rotation, translation, rescaled to mm, units auto-detected)")
    print("| faces | detected units | centres | count change % | max move (mm) | p99 move (mm) |")
    print("|---:|:---:|---:|---:|---:|---:|")
    for r in rows:
        v = r["invariance"]
        print(f"| {r['faces']:,} | {v['units']} | {v['count']} | {v['count_change_pct']:.2f} | "
              f"{v['moved_max_mm']:.4f} | {v['moved_p99_mm']:.4f} |")

    print("\npoint clouds (100k points sampled from the 26.7k-face body; damaged = 2 mm noise and"
          " six holes removing 15 % of the points); inside test = winding number of the oriented points")
    print("| damaged | normals | time (s) | centres | inside % | radius err p95 (mm) |")
    print("|:---:|:---:|---:|---:|---:|---:|")
    for r in cloud_rows:
        print(f"| {'yes' if r['damaged'] else 'no'} | {'given' if r['normals'] else 'estimated'} | "
              f"{r['seconds']:.3f} | {r['centres']} | {r['inside_pct']:.2f} | {r['radius_err_p95_mm']:.2f} |")

    if real_rows:
        print("\nreal meshes (../shared/data/realval, each under a seeded SO(3) rotation, in mm; load + interior)")
        print("| mesh | faces | kept by cleaning | watertight | time (s) | centres | inside the mesh % |")
        print("|---|---:|---:|:---:|---:|---:|---:|")
        for r in real_rows:
            print(f"| {r['name']} | {r['faces']:,} | {r['kept']:,} | {'yes' if r['watertight'] else 'no'} | "
                  f"{r['seconds']:.2f} | {r['centres']} | {r['inside_pct']:.1f} |")
        print(f"| median | | | | {np.median([r['seconds'] for r in real_rows]):.2f} | "
              f"{np.median([r['centres'] for r in real_rows]):.0f} | {min(r['inside_pct'] for r in real_rows):.1f} (min) |")


if __name__ == "__main__":
    main()