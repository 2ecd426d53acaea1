"""`scanrig serve` under load: N concurrent uploads of a ~50 MB scan.

    python benchmarks/serve.py [--uploads 20] [--workers 1]

The scan: the committed test body subdivided 3 times (1.7 M faces), turned and in
millimetres, as binary PLY with double positions and float normals (~53 MB). The
server runs as `scanrig serve` in its own process; N client threads stream the file
(never read whole) at the same moment, then poll their job every 0.1 s. Prints per
upload: the upload's duration, the time from the upload's end to the first progress
the page gets (the job's status: queued with its place, or running with its stage),
the wait until its rigging started, and until it was done; whether any was lost; and
the peak memory of the server process alone and with its workers, sampled every 0.1 s.
"""
import argparse
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))
from bodies import body  # noqa: E402


def write_big_scan(path: Path, subdivisions: int = 3) -> int:
    mesh = body(subdivisions=subdivisions)
    rotation = Rotation.from_euler("xyz", [80, 10, -30], degrees=True).as_matrix()
    vertices = np.asarray(mesh.vertices) @ rotation.T * 1000.0
    normals = np.asarray(mesh.vertex_normals, np.float32) @ rotation.T.astype(np.float32)
    vertex = np.empty(len(vertices), [("p", "<f8", 3), ("n", "<f4", 3)])
    vertex["p"], vertex["n"] = vertices, normals
    face = np.empty(len(mesh.faces), [("k", "u1"), ("i", "<i4", 3)])
    face["k"], face["i"] = 3, mesh.faces
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(vertices)}\nproperty double x\nproperty double y\nproperty double z\n"
              "property float nx\nproperty float ny\nproperty float nz\n"
              f"element face {len(mesh.faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode())
        f.write(vertex.tobytes())
        f.write(face.tobytes())
    return len(mesh.faces)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _percentile(values, q):
    return float(np.percentile(values, q)) if values else float("nan")


def main():
    import httpx

    parser = argparse.ArgumentParser()
    parser.add_argument("--uploads", type=int, default=20)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, "
          f"{psutil.virtual_memory().total / 2 ** 30:.0f} GiB, python {platform.python_version()}")
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        scan = folder / "big.ply"
        faces = write_big_scan(scan)
        size = scan.stat().st_size
        print(f"data: {args.uploads} concurrent uploads of one {size / 1e6:.1f} MB binary PLY ({faces} faces, mm); "
              f"server workers {args.workers}")
        port = _free_port()
        server = subprocess.Popen([sys.executable, "-m", "scanrig", "serve", "--port", str(port), "--jobs",
                                   str(folder / "jobs"), "--workers", str(args.workers)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        url = f"http://127.0.0.1:{port}"
        while True:
            try:
                httpx.get(url + "/api/motions", timeout=1)
                break
            except httpx.HTTPError:
                time.sleep(0.2)
        time.sleep(3)  # the workers load their models

        peak = {"bytes": 0, "server": 0}
        stop = threading.Event()

        def sample():
            process = psutil.Process(server.pid)
            while not stop.is_set():
                try:
                    own = process.memory_info().rss
                    total = own + sum(p.memory_info().rss for p in process.children(recursive=True))
                    peak["bytes"], peak["server"] = max(peak["bytes"], total), max(peak["server"], own)
                except psutil.Error:
                    pass
                time.sleep(0.1)

        results = [None] * args.uploads
        barrier = threading.Barrier(args.uploads)

        def client(i):
            record = {}
            with httpx.Client(timeout=600) as http:
                barrier.wait()
                start = time.perf_counter()
                with open(scan, "rb") as f:  # streamed from disk in chunks
                    response = http.post(f"{url}/api/jobs", params={"name": f"big{i}.ply"}, content=f)
                record["upload"] = time.perf_counter() - start
                if response.status_code != 201:
                    record["error"] = response.text
                    results[i] = record
                    return
                job = response.json()["id"]
                uploaded = time.perf_counter()
                while True:
                    status = http.get(f"{url}/api/jobs/{job}").json()
                    now = time.perf_counter()
                    record.setdefault("first_progress", now - uploaded)
                    if status["state"] == "running":
                        record.setdefault("started", now - uploaded)
                    if status["state"] in ("done", "failed"):
                        record["done"] = now - uploaded
                        record["state"] = status["state"]
                        record["error"] = status.get("error")
                        break
                    time.sleep(0.1)
            results[i] = record

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        start = time.perf_counter()
        threads = [threading.Thread(target=client, args=(i,)) for i in range(args.uploads)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.perf_counter() - start
        stop.set()
        server.terminate()
        server.wait(timeout=30)

    done = [r for r in results if r and r.get("state") == "done"]
    lost = [r for r in results if not r or r.get("state") != "done"]
    column = lambda key: [r[key] for r in results if r and key in r]  # noqa: E731
    print("\n| per upload | median s | p95 s | max s |\n|---|---:|---:|---:|")
    for key, label in (("upload", "upload (50 MB streamed)"), ("first_progress", "upload end -> first progress"),
                       ("started", "upload end -> rigging starts"), ("done", "upload end -> done")):
        values = column(key)
        print(f"| {label} | {_percentile(values, 50):.3f} | {_percentile(values, 95):.3f} | {max(values):.3f} |")
    print(f"\n{len(done)} of {args.uploads} done, {len(lost)} lost or failed"
          + (f": {[r.get('error') for r in lost][:3]}" if lost else ""))
    print(f"wall {wall:.1f} s; peak memory: the server process {peak['server'] / 2 ** 20:.0f} MiB, with its "
          f"worker processes {peak['bytes'] / 2 ** 20:.0f} MiB (the uploads together: "
          f"{args.uploads * size / 2 ** 20:.0f} MiB)")


if __name__ == "__main__":
    main()
