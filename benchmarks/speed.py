"""Speed of the whole chain: `scanrig.rig()` on the test body subdivided to ~107k faces
(every stage, in process, models loaded), the `scanrig rig` command's wall time
including start-up (Python, the libraries, the weights), rig() on the same body as a
textured OBJ cut into UV charts (its mesh as given skinned too), and rig() once on the body
subdivided to 1.7M faces with the process's peak memory (the speed issue's targets:
0.7 s, 1.0 s, and 3 s within 2 GB).

    python benchmarks/speed.py [--repeats 5] [--no-large]
"""
import argparse
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))
import scanrig  # noqa: E402
from bodies import body  # noqa: E402


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-large", action="store_true", help="skip the 1.7M-face scan")
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores")
    mesh = body(subdivisions=1)
    rotation = Rotation.from_euler("xyz", [70, -20, 130], degrees=True).as_matrix()
    vertices = np.asarray(mesh.vertices) @ rotation.T * 1000.0  # a raw scan: turned, in mm
    faces = np.asarray(mesh.faces)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "scan100k.ply"
        trimesh.Trimesh(vertices, faces, process=False).export(path)
        scanrig.rig(path)  # load the models once, as a server or batch worker would
        walls, stages = [], []
        for _ in range(args.repeats):
            start = time.perf_counter()
            result = scanrig.rig(path)
            walls.append(time.perf_counter() - start)
            stages.append(result.timings)
        print(f"{len(faces):,} faces: rig() median {np.median(walls):.3f} s (min {min(walls):.3f}) over "
              f"{args.repeats} runs")
        print("| stage | median s |\n|---|---:|")
        for stage in stages[0]:
            print(f"| {stage} | {np.median([s.get(stage, 0) for s in stages]):.3f} |")
        commands = []
        for _ in range(3):
            start = time.perf_counter()
            subprocess.run([sys.executable, "-m", "scanrig", "rig", str(path), "--out", folder],
                           check=True, capture_output=True)
            commands.append(time.perf_counter() - start)
        print(f"`scanrig rig` (json + glb), wall including start-up: median {np.median(commands):.2f} s")
        # the same body as a textured OBJ, cut into UV charts as a textured export holds it
        from PIL import Image
        from textured import cut_into_charts

        textured = cut_into_charts(trimesh.Trimesh(vertices, faces, process=False), Image.new("RGB", (64, 64)))
        textured.export(Path(folder) / "textured.obj")
        walls, skins = [], []
        for _ in range(args.repeats):
            start = time.perf_counter()
            result = scanrig.rig(Path(folder) / "textured.obj")
            walls.append(time.perf_counter() - start)
            skins.append(result.timings["skin"])
        print(f"the same as a textured OBJ ({len(textured.vertices) - len(vertices):,} seam copies): rig() median "
              f"{np.median(walls):.3f} s, its skin {np.median(skins):.3f} s")
    if not args.no_large:
        large = body(subdivisions=3)
        start = time.perf_counter()
        result = scanrig.rig((np.asarray(large.vertices) * 1000.0, np.asarray(large.faces)))
        wall = time.perf_counter() - start
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20  # KiB on Linux
        stages = ", ".join(f"{stage} {seconds:.2f}" for stage, seconds in result.timings.items())
        print(f"{len(large.faces):,} faces: rig() {wall:.2f} s ({stages}); the process's peak memory {peak:.2f} GiB")


if __name__ == "__main__":
    main()
