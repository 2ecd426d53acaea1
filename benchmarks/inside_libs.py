"""Which library for the inside test and the distances? Measured, not guessed.

    python benchmarks/inside_libs.py

On the benchmark body subdivided once (106,768 faces) with holes punched (so it is not
watertight), for the octree leaves that interior_cloud actually queries: wall time of
each candidate and its disagreement with libigl's exact (slow) winding number.
"""
import sys
import time
from pathlib import Path

import igl
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))
from bodies import body  # noqa: E402
from scanrig import interior as I  # noqa: E402
from scanrig.geometry import WindingNumbers  # noqa: E402
from scanrig.io import load_scan  # noqa: E402


def timed(function, *args):
    start = time.perf_counter()
    result = function(*args)
    return result, time.perf_counter() - start


def main():
    mesh = body(1)
    rng = np.random.default_rng(0)
    centres = mesh.triangles_center[rng.choice(len(mesh.faces), 6, replace=False)]
    near = np.min(np.linalg.norm(mesh.triangles_center[:, None] - centres[None], axis=2), axis=1)
    scan = load_scan((mesh.vertices, mesh.faces[near > 0.05]))
    v, f = scan.vertices, scan.faces
    surface = I._MeshSurface(v, f)
    queries, _, _ = I._octree_leaves(surface, 0.01)
    queries = queries @ surface.rotation.T + surface.origin  # back to the scan's frame
    print(f"{len(f):,} faces (holed), {len(queries):,} queries (octree leaves)\n")
    exact, t_exact = timed(igl.winding_number, v, f, queries)
    truth = exact > 0.5
    rows = [("libigl winding_number (exact)", t_exact, 0)]
    fast, t = timed(igl.fast_winding_number, v, f, queries)
    rows.append(("libigl fast_winding_number (soup)", t, int(((fast > 0.5) != truth).sum())))
    accuracy = I.InteriorOptions().mesh_accuracy
    winding, t_build = timed(WindingNumbers, v, f, accuracy)
    ours, t = timed(winding, queries)
    rows.append((f"scanrig geometry.WindingNumbers (libigl's FastWindingNumberBVH, accuracy {accuracy}; "
                 f"+{t_build:.2f} s build, once per scan)", t, int(((ours > 0.5) != truth).sum())))
    try:
        import point_cloud_utils as pcu
        w, t = timed(pcu.triangle_soup_fast_winding_number, v, f, queries)
        rows.append(("point-cloud-utils triangle_soup_fast_winding_number", t, int(((w > 0.5) != truth).sum())))
        sdf, t = timed(lambda: pcu.signed_distance_to_mesh(queries, v, f)[0])
        rows.append(("point-cloud-utils signed_distance_to_mesh (pseudonormal sign)", t, int(((sdf < 0) != truth).sum())))
    except ImportError:
        rows.append(("point-cloud-utils: not installed", float("nan"), -1))
    s, t = timed(lambda: igl.signed_distance(queries, v, f, igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)[0])
    rows.append(("libigl signed_distance (fast winding sign, exact distance)", t, int(((s < 0) != truth).sum())))
    try:
        import pysdf
        sdf_fn, t_build = timed(pysdf.SDF, v, f)
        inside, t = timed(sdf_fn.contains, queries)
        rows.append((f"pysdf contains (ray parity; +{t_build:.2f} s build)", t, int((inside != truth).sum())))
    except ImportError:
        rows.append(("pysdf: not installed", float("nan"), -1))
    print("| inside test | wall (s) | disagreements with exact |")
    print("|---|---:|---:|")
    for name, seconds, wrong in rows:
        print(f"| {name} | {seconds:.3f} | {wrong} |")

    # against the holed mesh with the caps interior_cloud made, which the samples stand for
    frame_v = (v - surface.origin) @ surface.rotation
    capped_v = np.vstack([frame_v, surface.wn_vertices]) @ surface.rotation.T + surface.origin
    capped_f = np.vstack([f, surface.cap_faces + len(frame_v)])
    squared, t_exact = timed(lambda: igl.point_mesh_squared_distance(queries, capped_v, capped_f)[0])
    exact_d = np.sqrt(squared)
    sample_tree_d, t_tree = timed(lambda: surface.tree.query(
        (queries - surface.origin) @ surface.rotation, workers=-1)[0])
    deep = exact_d > 0.005
    error_mm = np.abs(sample_tree_d - exact_d)[deep] * 1000
    print("\n| unsigned distance | wall (s) | error p95 / max (mm), points >= 5 mm deep |")
    print("|---|---:|---:|")
    print(f"| libigl point_mesh_squared_distance (exact, AABB, capped mesh) | {t_exact:.3f} | 0 / 0 |")
    print(f"| scipy cKDTree over 4 mm surface samples (ours) | {t_tree:.3f} | "
          f"{np.percentile(error_mm, 95):.2f} / {error_mm.max():.2f} |")


if __name__ == "__main__":
    main()
