"""Inputs and outputs on object storage (a real S3-compatible server on this machine,
tests/s3_server.py): `scanrig rig` and `scanrig batch` from s3:// to s3://, the same
rigs as from local files, resuming, failures, a killed worker; and the per-scan
limits of a batch."""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from scanrig import storage
from scanrig.batch import run_batch
from scanrig.cli import main
from scanrig.limits import ScanLimits

pytestmark = pytest.mark.slow  # an S3 server, Dask clusters and worker processes
EXAMPLE = Path(__file__).parents[1] / "examples" / "scan.ply"


def _upload(s3, n, prefix="scans/in"):
    s3.mkdir("scans")
    for i in range(n):
        s3.put_file(str(EXAMPLE), f"{prefix}/{'deep/' if i % 2 else ''}scan{i:02d}.ply")


def _log(s3, out="scans/out"):
    s3.invalidate_cache()
    return [json.loads(line) for line in s3.cat_file(f"{out}/batch.jsonl").decode().splitlines()]


def test_names_and_listings_are_the_same_for_paths_and_urls(s3, tmp_path):
    _upload(s3, 2)
    (tmp_path / "in" / "deep").mkdir(parents=True)
    (tmp_path / "in" / "scan00.ply").write_bytes(EXAMPLE.read_bytes())
    (tmp_path / "in" / "deep" / "scan01.ply").write_bytes(EXAMPLE.read_bytes())
    for root in ("s3://scans/in", str(tmp_path / "in")):
        files, kind = storage.find(root)
        assert kind == "folder" and [str(r) for _, r in files] == ["deep/scan01.ply", "scan00.ply"]
        assert storage.listing(root) == {storage.join(root, "scan00.ply"), storage.join(root, "deep/scan01.ply")}
        assert storage.find(storage.join(root, "*.ply"))[1] == "glob"
        assert storage.find(storage.join(root, "nothing.ply")) == ([], "missing")
        log = storage.join(root, "out/log.txt")
        storage.append_text(log, "a\n")
        storage.append_text(log, "b\n")
        with storage.local_copy(log) as path:
            assert path.read_text() == "a\nb\n"
        storage.remove(log)
        assert log not in storage.listing(root)
    with pytest.raises(ValueError, match="over the limit of 1 KB"):
        with storage.local_copy("s3://scans/in/scan00.ply", ScanLimits(max_bytes=1024)):
            pass


def test_rig_reads_and_writes_urls(s3, tmp_path, capsys):
    _upload(s3, 1)
    assert main(["rig", "s3://scans/in/scan00.ply", "--out", "s3://scans/rigs", "--format", "json,glb"]) == 0
    assert s3.cat_file("scans/rigs/scan00.rig.glb")[:4] == b"glTF"
    remote = json.loads(s3.cat_file("scans/rigs/scan00.rig.json"))
    assert main(["rig", str(EXAMPLE), "--out", str(tmp_path), "--format", "json"]) == 0
    local = json.loads((tmp_path / "scan.rig.json").read_text())
    assert remote["input"] == "scan00.ply"
    assert np.allclose([remote["joints"][j] for j in local["joints"]], list(local["joints"].values()), atol=1e-6)
    capsys.readouterr()
    assert main(["rig", "s3://scans/in/none.ply", "--out", "s3://scans/rigs"]) == 2
    assert "s3://scans/in/none.ply: file not found" in capsys.readouterr().err
    assert main(["rig", "nosuch://x/y.ply"]) == 2
    assert "nosuch://x/y.ply: cannot read" in capsys.readouterr().err


def test_a_scan_on_s3_comes_with_the_files_it_refers_to(s3, tmp_path, body):
    """An OBJ on object storage brings its .mtl and its texture, a .gltf its buffers, an
    FBX its texture (downloaded alone, the OBJ's GLB had no texture and the .gltf could not be read):
    the GLB rigged from s3:// carries the texture's own bytes."""
    import io

    import pygltflib
    import trimesh
    from PIL import Image

    uv = (body.vertices[:, :2] - body.vertices[:, :2].min(0)) / np.ptp(body.vertices[:, :2], axis=0)
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (32, 32, 3)).astype(np.uint8)).save(tmp_path / "t.jpg")
    textured = trimesh.Trimesh(body.vertices, body.faces, process=False,
                               visual=trimesh.visual.TextureVisuals(uv=uv, image=Image.open(tmp_path / "t.jpg")))
    (tmp_path / "obj").mkdir()
    textured.export(tmp_path / "obj" / "scan.obj")
    (tmp_path / "gltf").mkdir()
    for name, data in trimesh.exchange.gltf.export_gltf(trimesh.Scene(textured)).items():
        (tmp_path / "gltf" / name).write_bytes(data)
    s3.mkdir("scans")
    s3.put(str(tmp_path / "obj"), "scans/obj", recursive=True)
    s3.put(str(tmp_path / "gltf"), "scans/gltf", recursive=True)
    texture = next(p for p in (tmp_path / "obj").iterdir() if p.suffix in (".jpg", ".jpeg")).read_bytes()
    for scan in ("s3://scans/obj/scan.obj", "s3://scans/gltf/model.gltf"):
        assert main(["rig", scan, "--out", "s3://scans/rigs", "--format", "glb"]) == 0
    data = Path(__file__).parent / "data"  # an FBX with its texture beside it
    s3.put_file(str(data / "sphere_textured.fbx"), "scans/fbx/sphere_textured.fbx")
    s3.put_file(str(data / "skin.png"), "scans/fbx/skin.png")
    with storage.local_copy("s3://scans/fbx/sphere_textured.fbx") as local:
        assert (local.parent / "skin.png").read_bytes() == (data / "skin.png").read_bytes()
    s3.pipe_file("scans/secret.mtl", b"newmtl x\n")  # a name that leads out of the scan's folder stays out
    s3.pipe_file("scans/evil/scan.obj", b"mtllib ../secret.mtl\nmtllib sub/../../secret.mtl\nv 0 0 0\n")
    with storage.local_copy("s3://scans/evil/scan.obj") as local:
        assert not (local.parent.parent / "secret.mtl").exists()
        assert [p.name for p in local.parent.rglob("*")] == ["scan.obj"]
    for stem in ("scan", "model"):
        document = pygltflib.GLTF2().load_from_bytes(s3.cat_file(f"scans/rigs/{stem}.rig.glb"))
        view = document.bufferViews[document.images[0].bufferView]
        given = document.binary_blob()[view.byteOffset:view.byteOffset + view.byteLength]
        assert given == texture if stem == "scan" else Image.open(io.BytesIO(given)).size == (32, 32)


def test_batch_from_s3_to_s3_resumes_and_fails_alone(s3):
    _upload(s3, 3)
    s3.pipe_file("scans/in/broken.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n")
    summary = run_batch(["s3://scans/in", "s3://scans/nothing/*.ply"], "s3://scans/out", workers=2, progress=False)
    assert len(summary["done"]) == 3
    assert sorted(name for name, _ in summary["failed"]) == ["s3://scans/in/broken.ply", "s3://scans/nothing/*.ply"]
    assert sorted(s3.find("scans/out")) == sorted(
        [f"scans/out/{d}scan{i:02d}.rig.{f}" for i, d in ((0, ""), (1, "deep/"), (2, "")) for f in ("glb", "json")]
        + ["scans/out/batch.jsonl"])
    again = run_batch(["s3://scans/in"], "s3://scans/out", workers=1, progress=False)
    assert len(again["skipped"]) == 3 and not again["done"]
    statuses = [r["status"] for r in _log(s3)]
    assert statuses.count("done") == 3 and statuses.count("skipped") == 3


def test_a_killed_worker_loses_no_scan_on_s3(s3):
    _upload(s3, 6)
    command = [sys.executable, "-m", "scanrig", "batch", "s3://scans/in", "--out", "s3://scans/out", "--workers", "2",
               "--quiet", "--format", "json"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    start = time.monotonic()
    while not any(p.endswith(".rig.json") for p in s3.find("scans/out")):  # one scan finished
        assert process.poll() is None and time.monotonic() - start < 240
        s3.invalidate_cache()
        time.sleep(0.2)
    import psutil

    # the newest process is a scan's rigging child (limits.run_limited); its parent a Dask worker
    newest = max(psutil.Process(process.pid).children(recursive=True), key=lambda p: p.create_time())
    worker = newest.parent()
    worker.send_signal(signal.SIGKILL)
    stdout, stderr = process.communicate(timeout=300)
    assert process.returncode == 0, stderr
    done = [r["input"] for r in _log(s3) if r["status"] == "done"]
    assert len(done) == len(set(done)) == 6  # every scan once
    time.sleep(0.5)
    assert not newest.is_running()  # the killed worker's child died with it
    for i in range(6):
        rig = json.loads(s3.cat_file(f"scans/out/{'deep/' if i % 2 else ''}scan{i:02d}.rig.json"))
        assert len(rig["joints"]) == 21


def test_a_scan_over_its_limits_fails_with_the_reason(tmp_path, capsys):
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "scan.ply").write_bytes(EXAMPLE.read_bytes())
    out = tmp_path / "out"
    for flags, reason in ((["--max-seconds", "0.5"], "took over the limit of 0.5 s"),
                          (["--max-memory-gb", "0.002"], "needed over the memory limit of 2.05 MB"),
                          (["--max-faces", "1000"], "faces is over the limit of 1,000")):
        code = main(["batch", str(tmp_path / "in"), "--out", str(out), "--quiet", "--workers", "1", *flags])
        err = capsys.readouterr().err
        assert code == 2 and reason in err, (flags, err)
        assert sorted(p.name for p in out.iterdir()) == ["batch.jsonl"]  # nothing partial
    assert main(["batch", str(tmp_path / "in"), "--out", str(out), "--max-seconds", "0"]) == 2
    assert "max-seconds must be positive" in capsys.readouterr().err


def test_a_store_out_of_reach_is_one_line(tmp_path, capsys):
    from s3_server import environment

    unreachable = {"AWS_ACCESS_KEY_ID": "x", "AWS_SECRET_ACCESS_KEY": "y", "AWS_DEFAULT_REGION": "us-east-1",
                   "AWS_ENDPOINT_URL": "http://127.0.0.1:1"}
    with environment(unreachable):
        assert main(["rig", "s3://bucket/in/scan.ply"]) == 2
        assert main(["batch", "s3://bucket/in", "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("Could not connect to the endpoint" in line for line in err), err
