"""`scanrig serve` under load: N concurrent uploads of a ~50 MB scan.

    python benchmarks/serve.py [--uploads 20] [--workers 1] [--skip-load]

The scan: the committed test body subdivided 3 times (1.7 M faces), turned and in
millimetres, as binary PLY with double positions and float normals (~53 MB). The
server runs as `scanrig serve` in its own process; N client threads stream the file
(never read whole) at the same moment, then poll their job every 0.1 s. Prints per
upload: the upload's duration, the time from the upload's end to the first progress
the page gets (the job's status: queued with its place, or running with its stage),
the wait until its rigging started, and until it was done; whether any was lost; and
the peak memory of the server process alone and with its workers, sampled every 0.1 s;
and the latency of the page's own GETs (the page and a job's status, every 0.1 s)
while the uploads stream in (target p95 under 100 ms).

Then what a hostile or unlucky day brings, on a fresh server (--skip-load runs only
this part): a 25 M-point PLY (300 MB) upload and a normal scan queued behind it (refused
or finished within the limits, the queue moves); DELETE of a running job (its work
stops within 2 s); SIGKILL of the server mid-job (no process left, the job resumed once
after a restart, its outputs written once).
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
    parser = argparse.ArgumentParser()
    parser.add_argument("--uploads", type=int, default=20)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--skip-load", action="store_true", help="only the hostile-day checks")
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, "
          f"{psutil.virtual_memory().total / 2 ** 30:.0f} GiB, python {platform.python_version()}")
    if not args.skip_load:
        load(args)
    hostile_day()


def _start(port, jobs, workers=1):
    import httpx

    server = subprocess.Popen([sys.executable, "-m", "scanrig", "serve", "--port", str(port), "--jobs", str(jobs),
                               "--workers", str(workers)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while True:
        try:
            httpx.get(f"http://127.0.0.1:{port}/api/motions", timeout=1)
            return server
        except httpx.HTTPError:
            time.sleep(0.2)


def _wait(http, url, job, states=("done", "failed"), timeout=600):
    start = time.perf_counter()
    while time.perf_counter() - start < timeout:
        status = http.get(f"{url}/api/jobs/{job}").json()
        if status.get("state") in states:
            return status, time.perf_counter() - start
        time.sleep(0.05)
    raise TimeoutError(job)


def hostile_day():
    import httpx

    example = ROOT / "examples" / "scan.ply"
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        huge = folder / "huge.ply"
        count = 25_000_000
        with open(huge, "wb") as f:  # a photogrammetry cloud: 25 M points, float xyz
            f.write(f"ply\nformat binary_little_endian 1.0\nelement vertex {count}\nproperty float x\n"
                    "property float y\nproperty float z\nend_header\n".encode())
            rng = np.random.default_rng(0)
            for _ in range(25):
                f.write((rng.random((count // 25, 3), np.float32) * [0.5, 1.7, 0.3]).astype("<f4").tobytes())
        port = _free_port()
        url = f"http://127.0.0.1:{port}"
        server = _start(port, folder / "jobs")
        print(f"\nhostile day: a {huge.stat().st_size / 1e6:.0f} MB PLY of {count:,} points, then the example scan")
        with httpx.Client(timeout=600) as http:
            start = time.perf_counter()
            with open(huge, "rb") as f:
                big = http.post(f"{url}/api/jobs", params={"name": "huge.ply"}, content=f)
            uploaded = time.perf_counter() - start
            small = http.post(f"{url}/api/jobs", params={"name": "scan.ply"}, content=example.read_bytes()).json()
            if big.status_code == 201:
                status, seconds = _wait(http, url, big.json()["id"])
                print(f"- 25 M points: uploaded in {uploaded:.1f} s, {status['state']} {seconds:.2f} s later"
                      f" ({status.get('error')})")
            else:
                print(f"- 25 M points: refused with {big.status_code} {big.json().get('error')}")
            status, seconds = _wait(http, url, small["id"])
            print(f"- the scan queued behind it: {status['state']} {seconds:.1f} s after its upload")

            job = http.post(f"{url}/api/jobs", params={"name": "scan.ply"}, content=example.read_bytes()).json()
            _wait(http, url, job["id"], states=("running",))
            time.sleep(1.0)
            workers = psutil.Process(server.pid).children(recursive=True)
            busy = [p for p in workers if p.children()]
            start = time.perf_counter()
            http.delete(f"{url}/api/jobs/{job['id']}")
            while any(p.children() for p in busy):
                time.sleep(0.02)
            print(f"- DELETE of a running job: its work stopped {time.perf_counter() - start:.2f} s later "
                  f"(target <= 2 s); {len(busy)} busy worker(s) seen")

            job = http.post(f"{url}/api/jobs", params={"name": "scan.ply"}, content=example.read_bytes()).json()
            _wait(http, url, job["id"], states=("running",))
            time.sleep(1.0)
            tree = psutil.Process(server.pid).children(recursive=True)
            server.kill()
            server.wait()
            time.sleep(2.0)
            left = [p for p in tree if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
            server = _start(port, folder / "jobs")
            status, seconds = _wait(http, url, job["id"])
            time.sleep(3.0)  # time for a stale worker, were one left, to write again
            again = http.get(f"{url}/api/jobs/{job['id']}").json()
            print(f"- SIGKILL of the server mid-job: {len(left)} of its {len(tree)} processes left 2 s later; "
                  f"after a restart the job was {status['state']} {seconds:.1f} s later, version "
                  f"{status.get('version')} (3 s later: version {again.get('version')})")
        server.terminate()
        server.wait(timeout=30)


def load(args):
    import httpx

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

        latencies = []

        def probe():  # what an open page asks while the uploads stream in
            with httpx.Client(timeout=30) as http:
                while not stop.is_set():
                    for path in ("/", "/api/motions"):
                        start = time.perf_counter()
                        http.get(url + path)
                        latencies.append(time.perf_counter() - start)
                    time.sleep(0.1)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        prober = threading.Thread(target=probe, daemon=True)
        prober.start()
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
    print(f"page GETs during the uploads: {len(latencies)}, median {1000 * _percentile(latencies, 50):.0f} ms, "
          f"p95 {1000 * _percentile(latencies, 95):.0f} ms, max {1000 * max(latencies):.0f} ms (target p95 < 100 ms)")
    print(f"wall {wall:.1f} s; peak memory: the server process {peak['server'] / 2 ** 20:.0f} MiB, with its "
          f"worker processes {peak['bytes'] / 2 ** 20:.0f} MiB (the uploads together: "
          f"{args.uploads * size / 2 ** 20:.0f} MiB)")


if __name__ == "__main__":
    main()
