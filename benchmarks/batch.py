"""`scanrig batch` on a local Dask cluster against rigging in process.

    python benchmarks/batch.py [--scans 40] [--subdivisions 1] [--s3] [--batch-only]

The scans: the committed test body (subdivided to ~107k faces by default) under N
seeded SO(3) rotations, in millimetres, as PLY. Each way writes the GLB and JSON of
every scan:
- in process: a loop of rig() + save, as a user would write it, models loaded; and
  the same on one thread (OpenMP, BLAS), as a batch worker runs;
- batch with 1 and 2 workers (wall time of run_batch, cluster start and model loading
  included, and the steady rate between the first and last finished scan).
- two plain Python processes, each rigging half the scans in a loop: what two
  processes get from this machine with no Dask at all (start-up included).
- with --s3: batch with 2 workers from s3:// to s3:// on a real S3-compatible server
  started on this machine (moto's, tests/s3_server.py; it shares the cores), the
  scans uploaded first, the rigs compared with the local batch's.
Prints the throughput ratio of 2 workers over 1 (target >= 1.7x), the overhead per
scan of batch over the in-process loop (target <= 10 %), and with --s3 the S3 run's
throughput over the local-disk one (target >= 0.9x). --batch-only leaves out the
in-process and plain-process rows.
"""
import argparse
import datetime
import json
import os
import platform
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
sys.path.insert(0, str(ROOT / "tests"))
from bodies import body  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402


# one process's loop: start-up and model loading, then rig + save of every scan given
PLAIN_LOOP = """
import sys
from scanrig.cluster import limit_threads
limit_threads(1)
from scanrig.pipeline import load_models, rig
load_models()
for path in sys.argv[2:]:
    result = rig(path)
    for suffix in ("glb", "json"):
        result.save(sys.argv[1] + "/" + path.rsplit("/", 1)[-1][:-4] + ".rig." + suffix)
"""


def make_scans(folder: Path, n: int, subdivisions: int) -> list[Path]:
    mesh = body(subdivisions=subdivisions)
    paths = []
    for i in range(n):
        rotation = Rotation.random(random_state=1000 + i).as_matrix()
        path = folder / f"scan{i:03d}.ply"
        trimesh.Trimesh(np.asarray(mesh.vertices) @ rotation.T * 1000.0, mesh.faces, process=False).export(path)
        paths.append(path)
    return paths, len(mesh.faces)


def steady_rate(out: Path) -> float:
    """Scans per second between the first and the last finished scan (the log's times
    are whole seconds, so this is for runs of tens of seconds)."""
    records = [json.loads(l) for l in (out / "batch.jsonl").read_text().splitlines()]
    times = sorted(datetime.datetime.fromisoformat(r["time"]).timestamp() for r in records if r["status"] == "done")
    return (len(times) - 1) / max(times[-1] - times[0], 1e-9)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--scans", type=int, default=40)
    parser.add_argument("--subdivisions", type=int, default=1)
    parser.add_argument("--s3", action="store_true", help="also from and to a local S3 server")
    parser.add_argument("--batch-only", action="store_true", help="only the batch rows")
    args = parser.parse_args()
    from threadpoolctl import threadpool_info

    from scanrig.batch import run_batch
    from scanrig.pipeline import load_models, rig

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}")
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        (folder / "in").mkdir()
        scans, faces = make_scans(folder / "in", args.scans, args.subdivisions)
        print(f"data: {args.scans} rotated copies of the test body, {faces} faces each, mm, PLY")

        load_models()

        def loop(name):
            start = time.perf_counter()
            for path in scans:
                result = rig(path)
                for suffix in ("glb", "json"):
                    result.save(folder / name / f"{path.stem}.rig.{suffix}")
            return time.perf_counter() - start

        rows = {}
        if not args.batch_only:
            in_process = loop("inproc")
            threads = max(pool["num_threads"] for pool in threadpool_info())
            rows[f"in process, {threads} threads"] = (in_process, args.scans / in_process)
            with threadpool_limits(1):  # OpenMP and BLAS: as one batch worker
                one_thread = loop("inproc1")
            rows["in process, 1 thread (as a worker)"] = (one_thread, args.scans / one_thread)
            # the machine's own ceiling: two plain processes, each rigging half in a loop
            plain = [sys.executable, "-c", PLAIN_LOOP]
            start = time.perf_counter()
            halves = [subprocess.Popen(plain + [str(folder / f"plain{h}")] + [str(p) for p in scans[h::2]],
                                       env={**os.environ, "OMP_NUM_THREADS": "1"}) for h in (0, 1)]
            assert all(h.wait() == 0 for h in halves)
            rows["2 plain processes, 1 thread each"] = (time.perf_counter() - start, float("nan"))

        for workers in (1, 2):
            out = folder / f"batch{workers}"
            summary = run_batch([str(folder / "in")], out, workers=workers, progress=False)
            assert len(summary["done"]) == args.scans, summary["failed"]
            rows[f"batch, {workers} worker{'s' * (workers > 1)}"] = (summary["seconds"], steady_rate(out))
        if args.s3:
            rows["batch, 2 workers, s3:// to s3://"], difference = s3_run(folder, args.scans)

    print("\n| way | wall s | s per scan | steady scans/s |\n|---|---:|---:|---:|")
    for name, (seconds, rate) in rows.items():
        print(f"| {name} | {seconds:.1f} | {seconds / args.scans:.3f} | {rate:.3f} |")
    one, two = rows["batch, 1 worker"], rows["batch, 2 workers"]
    print(f"\nthroughput, 2 workers over 1: {one[0] / two[0]:.2f}x wall, {two[1] / one[1]:.2f}x steady "
          f"(target >= 1.7x)")
    if not args.batch_only:
        print(f"the machine's ceiling, 2 plain processes over the in-process loop: "
              f"{in_process / rows['2 plain processes, 1 thread each'][0]:.2f}x")
        for name, base in (("in process", in_process), ("in process on 1 thread", one_thread)):
            print(f"overhead per scan, batch (1 worker) over {name}: {one[0] / base - 1:+.1%} wall, "
                  f"{(1 / one[1]) / (base / args.scans) - 1:+.1%} steady (target <= 10 %)")
    if args.s3:
        s3 = rows["batch, 2 workers, s3:// to s3://"]
        print(f"throughput, s3:// over local disk (2 workers): {two[0] / s3[0]:.2f}x wall, {s3[1] / two[1]:.2f}x "
              f"steady (target >= 0.9x); rigs from S3 against local: joints differ by at most {difference:.2g}")


def s3_run(folder: Path, n: int):
    """Batch from and to a local S3 server: ((wall s, steady rate), the largest joint
    difference from the local batch's rigs)."""
    import fsspec
    from s3_server import environment, s3_server

    from scanrig.batch import run_batch

    with s3_server() as variables, environment(variables):
        s3 = fsspec.filesystem("s3", skip_instance_cache=True)
        s3.mkdir("bench")
        s3.put(str(folder / "in") + "/", "bench/in/", recursive=True)
        summary = run_batch(["s3://bench/in"], "s3://bench/out", workers=2, progress=False)
        assert len(summary["done"]) == n, summary["failed"]
        s3.get_file("bench/out/batch.jsonl", str(folder / "s3.jsonl"))
        difference = 0.0
        for path in sorted((folder / "batch2").glob("*.rig.json")):
            local = json.loads(path.read_text())["joints"]
            remote = json.loads(s3.cat_file(f"bench/out/{path.name}"))["joints"]
            difference = max(difference, max(abs(a - b) for j in local for a, b in zip(local[j], remote[j])))
    (folder / "s3").mkdir()
    (folder / "s3" / "batch.jsonl").write_bytes((folder / "s3.jsonl").read_bytes())
    return (summary["seconds"], steady_rate(folder / "s3")), difference


if __name__ == "__main__":
    main()
