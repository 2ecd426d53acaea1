"""`scanrig serve` through its HTTP API: upload, progress, result, joint correction,
animation, downloads; the upload limits, content checks and path-safety rules."""
import json
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from scanrig.animate import accessor_array, load_rig_glb
from scanrig.limits import ScanLimits
from scanrig.serve import check_content, create_app, display_name

pytestmark = pytest.mark.slow  # a server with worker processes


EXAMPLE = Path(__file__).parents[1] / "examples" / "scan.ply"
LIMIT = 2 * 2 ** 20  # the example scan is 0.7 MB


@pytest.fixture(scope="module")
def server(tmp_path_factory, viewer_assets):
    from fastapi.testclient import TestClient

    jobs = tmp_path_factory.mktemp("jobs")
    with TestClient(create_app(jobs, limits=ScanLimits(max_bytes=LIMIT), workers=1)) as client:
        client.jobs = jobs
        yield client


def _wait(client, job_id, timeout=180):
    start = time.monotonic()
    while True:
        status = client.get(f"/api/jobs/{job_id}").json()
        if status["state"] in ("done", "failed"):
            return status
        assert time.monotonic() - start < timeout
        time.sleep(0.2)


@pytest.fixture(scope="module")
def rigged(server):
    response = server.post("/api/jobs", params={"name": "../../My Scan (1).ply"}, content=EXAMPLE.read_bytes())
    assert response.status_code == 201
    first = response.json()
    assert first["state"] == "queued" and "position" in first
    return first, _wait(server, first["id"])


def test_upload_rigs_and_serves_the_files(server, rigged):
    first, status = rigged
    assert status["state"] == "done", status.get("error")
    assert status["name"] == "My_Scan_1_.ply"  # the name is shown, never used as a path
    assert len(status["joints"]) == 21 and status["version"] == 1
    # the joints the page marks for a person to check
    assert status["low_confidence"] == [n for n, c in status["confidence"].items() if c < 0.5]
    job = server.jobs / first["id"]
    assert (job / "scan.ply").read_bytes() == EXAMPLE.read_bytes()
    glb = server.get(f"/api/jobs/{first['id']}/files/glb")
    assert glb.status_code == 200 and glb.content[:4] == b"glTF"
    assert 'filename="My_Scan_1_.rig.glb"' in glb.headers["content-disposition"]
    rig = json.loads(server.get(f"/api/jobs/{first['id']}/files/json").content)
    assert rig["format"] == "scanrig.rig/1" and len(rig["joints"]) == 21
    assert server.get(f"/api/jobs/{first['id']}/files/bvh").text.startswith("HIERARCHY")
    # the state kept for corrections: the rig's arrays, far smaller than the GLB
    assert (job / "rig.npz").stat().st_size < 0.5 * len(glb.content) and not list(job.glob("*.pkl"))


def test_a_moved_joint_recomputes_the_skin(server, rigged, tmp_path):
    job_id = rigged[0]["id"]
    before = tmp_path / "before.glb"
    before.write_bytes(server.get(f"/api/jobs/{job_id}/files/glb").content)
    elbow = np.array(server.get(f"/api/jobs/{job_id}/files/json").json()["joints"]["l_elbow"])
    target = elbow + [0.0, 80.0, 0.0]  # the scan is in millimetres: 8 cm up
    response = server.put(f"/api/jobs/{job_id}/joints", json={"joints": {"l_elbow": target.tolist()}})
    assert response.status_code == 200, response.text
    assert response.json()["version"] == 2 and response.json()["confidence"]["l_elbow"] == 1.0
    assert "l_elbow" not in response.json()["low_confidence"]
    assert np.allclose(server.get(f"/api/jobs/{job_id}/files/json").json()["joints"]["l_elbow"], target, atol=1e-3)
    after = tmp_path / "after.glb"
    after.write_bytes(server.get(f"/api/jobs/{job_id}/files/glb").content)

    def weights(path):
        rig = load_rig_glb(path)
        primitive = rig.document.meshes[0].primitives[0]
        joints = rig.joints @ rig.to_input[:3, :3].T + rig.to_input[:3, 3]  # the input's frame, as the JSON
        return accessor_array(rig.document, primitive.attributes.WEIGHTS_0), joints

    (w0, j0), (w1, j1) = weights(before), weights(after)
    assert np.abs(w0 - w1).max() > 0.1          # some vertices now follow other bones
    assert np.allclose(j1[7], target, atol=1e-3)  # the GLB's skeleton moved too
    bad = server.put(f"/api/jobs/{job_id}/joints", json={"joints": {"nose": [0, 0, 0]}})
    assert bad.status_code == 400 and "nose" in bad.json()["error"]
    assert server.put(f"/api/jobs/{job_id}/joints", content=b"not json").status_code == 400


def test_a_bundled_motion_plays_on_the_rig(server, rigged):
    job_id = rigged[0]["id"]
    motions = server.get("/api/motions").json()["motions"]
    assert "cmu_mb_02_01_walk" in motions
    url = server.post(f"/api/jobs/{job_id}/animation", params={"motion": "cmu_mb_02_01_walk"}).json()["url"]
    animated = server.get(url)
    assert animated.status_code == 200 and animated.content[:4] == b"glTF"
    assert server.post(f"/api/jobs/{job_id}/animation", params={"motion": "../../x"}).status_code == 404


def test_upload_limits_and_content_checks(server):
    def refused(name, content, status, words, **kw):
        response = server.post("/api/jobs", params={"name": name}, content=content, **kw)
        assert response.status_code == status, response.text
        assert words in response.json()["error"]

    before = set(server.jobs.iterdir())
    refused("big.ply", b"ply\nformat ascii 1.0\n" + b"0" * LIMIT, 413, "upload limit")

    def chunks():  # no Content-Length: the limit is counted while streaming
        yield b"ply\nformat ascii 1.0\n"
        for _ in range(LIMIT // 65536 + 2):
            yield b"0" * 65536
    refused("big.ply", chunks(), 413, "upload limit")
    refused("scan.exe", b"MZ\x90\x00", 415, "unsupported file type .exe")
    refused("noext", b"ply\n", 415, "unsupported file type (none)")
    refused("scan.ply", b"", 400, "empty")
    refused("scan.ply", b"solid cube\nfacet normal 0 0 1\n", 415, "not a PLY")
    refused("scan.glb", b"PK\x03\x04zipfile", 415, "not a GLB")
    refused("scan.obj", b"\x89PNG\r\n\x1a\n\0\0\0binary", 415, "not an OBJ")
    assert set(server.jobs.iterdir()) == before  # nothing of a refused upload is kept


def test_content_sniffing_accepts_real_files(tmp_path, body):
    for suffix in (".ply", ".obj", ".stl", ".off", ".glb", ".3mf"):
        path = tmp_path / f"body{suffix}"
        body.export(path)
        assert check_content(path, suffix) is None, suffix
    (tmp_path / "points.xyz").write_text("0.1 0.2 0.3\n-1e-2 2 3\n")
    assert check_content(tmp_path / "points.xyz", ".xyz") is None
    (tmp_path / "points.csv").write_text("x,y,z,r,g,b\n0.1,0.2,0.3,255,0,0\n-1e-2,2,3,0,0,255\n4,5,6,1,1,1\n")
    assert check_content(tmp_path / "points.csv", ".csv") is None
    (tmp_path / "points.pts").write_text("2\n0.1 0.2 0.3 -1200 90 90 90\n-1e-2 2 3 -1100 80 80 80\n")
    assert check_content(tmp_path / "points.pts", ".pts") is None
    (tmp_path / "notes.txt").write_text("a letter\nnot a scan\n1 2 3\nmore words\nand more\n")
    assert check_content(tmp_path / "notes.txt", ".txt") == "the file's content is not a TXT file"
    np.save(tmp_path / "points.npy", np.zeros((10, 3)))
    assert check_content(tmp_path / "points.npy", ".npy") is None
    import laspy
    import pye57
    import pypcd4

    for encoding in ("ascii", "binary"):
        pypcd4.PointCloud.from_xyz_points(np.zeros((10, 3), np.float32)).save(
            tmp_path / "points.pcd", encoding=pypcd4.Encoding(encoding))
        assert check_content(tmp_path / "points.pcd", ".pcd") is None, encoding
    las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
    las.x = las.y = las.z = np.zeros(10)
    las.write(tmp_path / "points.las")
    assert check_content(tmp_path / "points.las", ".las") is None
    assert check_content(tmp_path / "points.npy", ".las") == "the file's content is not a LAS file"
    e57 = pye57.E57(str(tmp_path / "points.e57"), mode="w")
    e57.write_scan_raw({"cartesianX": np.zeros(10), "cartesianY": np.zeros(10), "cartesianZ": np.zeros(10)})
    e57.close()
    assert check_content(tmp_path / "points.e57", ".e57") is None
    data = Path(__file__).parent / "data"
    assert check_content(data / "sphere_moved.fbx", ".fbx") is None
    assert check_content(data / "sphere_moved.dae", ".dae") is None
    assert check_content(data / "sphere_moved.dae", ".fbx") == "the file's content is not a FBX file"
    (tmp_path / "scan.usda").write_text('#usda 1.0\ndef Mesh "scan" {}\n')
    assert check_content(tmp_path / "scan.usda", ".usda") is None
    assert check_content(tmp_path / "scan.usda", ".usdz") == "the file's content is not a USDZ file"
    with zipfile.ZipFile(tmp_path / "download.zip", "w") as archive:
        archive.write(tmp_path / "body.obj", "model/body.obj")
    assert check_content(tmp_path / "download.zip", ".zip") is None
    assert check_content(tmp_path / "scan.usda", ".zip") == "the file's content is not a ZIP file"


def test_a_zip_upload_rigs_its_scan_with_its_texture(server, body, tmp_path):
    """A .zip of an OBJ with its .mtl and texture (how a textured scan travels as one
    upload) is rigged, and its GLB carries the texture."""
    import trimesh
    from PIL import Image

    import pygltflib

    uv = (body.vertices[:, :2] - body.vertices[:, :2].min(0)) / np.ptp(body.vertices[:, :2], axis=0)
    mesh = trimesh.Trimesh(body.vertices, body.faces, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=uv, image=Image.new("RGB", (16, 16), (9, 99, 199))))
    (tmp_path / "scan").mkdir()
    mesh.export(tmp_path / "scan" / "scan.obj", include_normals=False)
    with zipfile.ZipFile(tmp_path / "scan.zip", "w", zipfile.ZIP_DEFLATED) as archive:
        for path in (tmp_path / "scan").iterdir():
            archive.write(path, f"scan/{path.name}")
    response = server.post("/api/jobs", params={"name": "scan.zip"}, content=(tmp_path / "scan.zip").read_bytes())
    assert response.status_code == 201
    status = _wait(server, response.json()["id"])
    assert status["state"] == "done", status.get("error")
    assert status["missing_files"] == []
    document = pygltflib.GLTF2().load_from_bytes(server.get(f"/api/jobs/{status['id']}/files/glb").content)
    assert document.images and document.materials[0].pbrMetallicRoughness.baseColorTexture is not None
    with zipfile.ZipFile(tmp_path / "bare.zip", "w") as archive:  # the OBJ alone: the page says what it lacks
        archive.write(tmp_path / "scan" / "scan.obj", "scan.obj")
    response = server.post("/api/jobs", params={"name": "bare.zip"}, content=(tmp_path / "bare.zip").read_bytes())
    status = _wait(server, response.json()["id"])
    library = next(line.split()[1] for line in (tmp_path / "scan" / "scan.obj").read_text().splitlines()
                   if line.startswith("mtllib"))
    assert status["state"] == "done" and status["missing_files"] == [library]


def test_names_and_ids_are_never_paths(server, rigged):
    assert display_name("../../etc/passwd") == "passwd"
    assert display_name("..") == "scan"
    for path in ("/api/jobs/..%2F..%2Fetc", "/api/jobs/" + "0" * 32, "/api/jobs/ABC",
                 f"/api/jobs/{rigged[0]['id']}/files/..%2Fstatus", f"/api/jobs/{rigged[0]['id']}/files/rig.pkl"):
        response = server.get(path)
        assert response.status_code == 404, path
        assert "error" in response.json()


def test_a_scan_that_cannot_be_rigged_fails_in_the_page(server, ball, tmp_path):
    path = tmp_path / "ball.ply"
    ball.export(path)
    response = server.post("/api/jobs", params={"name": "ball.ply"}, content=path.read_bytes())
    assert response.status_code == 201
    status = _wait(server, response.json()["id"])
    assert status["state"] == "failed" and "human" in status["error"]
    assert server.get(f"/api/jobs/{status['id']}/files/glb").status_code == 404


def test_the_page_offers_what_the_loader_reads(server):
    from scanrig.io import ARCHIVE_SUFFIXES, MESH_SUFFIXES, POINT_SUFFIXES

    formats = server.get("/api/formats").json()
    assert formats == {"meshes": list(MESH_SUFFIXES), "points": list(POINT_SUFFIXES),
                       "archives": list(ARCHIVE_SUFFIXES)}
    assert ".fbx" in formats["meshes"] and ".e57" in formats["points"]


def test_a_job_rigs_in_the_skeleton_asked_for(server):
    listed = server.get("/api/skeletons").json()["skeletons"]
    assert listed[0] == "scanrig" and {"biped", "makehuman"} <= set(listed)
    before = set(server.jobs.iterdir())
    for name in ("../../../etc/passwd", "nonsense"):  # names only, never a path on the server
        response = server.post("/api/jobs", params={"name": "scan.ply", "skeleton": name}, content=EXAMPLE.read_bytes())
        assert response.status_code == 400 and "unknown skeleton" in response.json()["error"]
    assert set(server.jobs.iterdir()) == before
    job = server.post("/api/jobs", params={"name": "scan.ply", "skeleton": "biped"}, content=EXAMPLE.read_bytes())
    status = _wait(server, job.json()["id"])
    assert status["state"] == "done", status.get("error")
    rig = json.loads(server.get(f"/api/jobs/{job.json()['id']}/files/json").content)
    assert rig["skeleton"] == "biped"


def test_delete_removes_the_job(server):
    job_id = server.post("/api/jobs", params={"name": "x.ply"}, content=EXAMPLE.read_bytes()).json()["id"]
    _wait(server, job_id)
    assert server.delete(f"/api/jobs/{job_id}").status_code == 200
    assert not (server.jobs / job_id).exists()
    assert server.get(f"/api/jobs/{job_id}").status_code == 404


def test_deleting_a_running_job_stops_its_work_at_once(server):
    """The rigging runs in a child of the worker (limits.run_limited); DELETE ends it
    within a poll, and the worker is free for the next job."""
    import psutil

    workers = [psutil.Process(p.pid) for p in server.app.state.jobs.rig_pool._processes.values()]
    job_id = server.post("/api/jobs", params={"name": "x.ply"}, content=EXAMPLE.read_bytes()).json()["id"]
    start = time.monotonic()
    while server.get(f"/api/jobs/{job_id}").json()["state"] != "running":
        assert time.monotonic() - start < 60, "the job never started"
        time.sleep(0.05)
    time.sleep(0.5)  # into the interior stage (rigging the example takes seconds)
    assert any(w.children() for w in workers)
    assert server.delete(f"/api/jobs/{job_id}").status_code == 200
    deleted = time.monotonic()
    while any(w.children() for w in workers):
        assert time.monotonic() - deleted < 2.0, "the work went on after DELETE"
        time.sleep(0.05)
    time.sleep(0.5)
    assert not (server.jobs / job_id).exists()


def test_other_sites_cannot_change_state_and_bad_requests_are_json(server, rigged):
    before = set(server.jobs.iterdir())
    for headers in ({"Origin": "https://evil.example"}, {"Sec-Fetch-Site": "cross-site"}):
        response = server.post("/api/jobs", params={"name": "x.ply"}, content=EXAMPLE.read_bytes(),
                               headers={"Content-Type": "text/plain", **headers})
        assert response.status_code == 403 and "another site" in response.json()["error"]
        job_id = rigged[0]["id"]
        assert server.delete(f"/api/jobs/{job_id}", headers=headers).status_code == 403
    assert set(server.jobs.iterdir()) == before
    same = server.post("/api/jobs", params={"name": "x.ply"}, content=b"", headers={"Origin": "http://testserver"})
    assert same.status_code == 400  # the page's own origin gets through (and is told the file is empty)
    assert server.get("/docs").status_code == 404 and server.get("/openapi.json").status_code == 404
    response = server.put(f"/api/jobs/{rigged[0]['id']}/joints", json={"joints": {"l_elbow": [1e200, 0, 0]}})
    assert response.status_code == 400 and "far outside the scan" in response.json()["error"]


def test_a_token_guards_every_request_but_the_assets(tmp_path, viewer_assets):
    from fastapi.testclient import TestClient

    client = TestClient(create_app(tmp_path / "jobs", token="s3cret"))  # no lifespan: no workers needed
    assert client.get("/api/motions").status_code == 401
    assert client.get("/", params={"token": "wrong"}).status_code == 401
    assert client.get("/api/motions", headers={"Authorization": "Bearer s3cret"}).status_code == 200
    assert client.get("/static/app.js").status_code == 200
    page = client.get("/", params={"token": "s3cret"})
    assert page.status_code == 200 and "scanrig_token" in page.headers["set-cookie"]
    assert "samesite=strict" in page.headers["set-cookie"].lower()
    assert client.get("/api/motions").status_code == 200  # the page's requests carry the cookie


def test_the_wheel_ships_a_working_viewer(tmp_path, viewer_assets):
    """A built wheel holds the three.js the page imports (setup.py copies it from
    node_modules at build time): installed without npm, the viewer's modules load."""
    import subprocess
    import sys
    import zipfile

    root = Path(__file__).parents[1]
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                    str(tmp_path), str(root)], check=True, capture_output=True)
    wheel = next(tmp_path.glob("scanrig-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {n.split("node_modules/three/", 1)[1] for n in names if "node_modules/three/" in n}
    assert {"build/three.module.js", "build/three.core.js", "examples/jsm/loaders/GLTFLoader.js"} <= shipped
    weights = {n.rsplit("/", 1)[1] for n in names if n.startswith("scanrig/weights/")}
    # every model rigging reads; not the training checkpoints (.pt), which rigging never opens
    assert {p.name for p in (root / "src" / "scanrig" / "weights").iterdir() if p.suffix != ".pt"} == weights
    assert wheel.stat().st_size < 8e6
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
                   check=True, capture_output=True)
    script = ("from fastapi.testclient import TestClient; from scanrig.serve import create_app, WEB; "
              "import sys; c = TestClient(create_app(sys.argv[1])); print(WEB); "
              "print(*[c.get(p).status_code for p in ('/vendor/three/build/three.module.js', "
              "'/vendor/three/examples/jsm/controls/OrbitControls.js', '/static/app.js')])")
    result = subprocess.run([sys.executable, "-c", script, str(tmp_path / "jobs")], capture_output=True, text=True,
                            env={**__import__("os").environ, "PYTHONPATH": str(target)}, check=True)
    where, codes = result.stdout.split("\n")[:2]
    assert where.startswith(str(target)) and codes == "200 200 200"


def test_serve_command_refuses_a_busy_port(tmp_path, capsys, viewer_assets):
    import socket

    from scanrig.cli import main

    with socket.create_server(("127.0.0.1", 0)) as busy:
        port = busy.getsockname()[1]
        assert main(["serve", "--port", str(port), "--jobs", str(tmp_path)]) == 2
    assert f"cannot listen on 127.0.0.1:{port} (address already in use)" in capsys.readouterr().err


KILLED_SERVER = """
import sys, time
from scanrig.serve import Jobs
jobs = Jobs(sys.argv[1])
jobs.start()
jobs.edit_pool.submit(time.sleep, 60)
for pool in (jobs.rig_pool, jobs.edit_pool):
    for process in pool._processes.values():
        print(process.pid, flush=True)
time.sleep(120)
"""


def test_a_killed_server_leaves_no_worker_behind(tmp_path):
    """SIGKILL gives the server no chance to stop its workers: they go with it (and a
    scan's rigging child with its worker: limits.die_with_parent)."""
    import psutil
    import signal
    import subprocess
    import sys

    server = subprocess.Popen([sys.executable, "-c", KILLED_SERVER, str(tmp_path / "jobs")], stdout=subprocess.PIPE,
                              text=True)
    workers = [psutil.Process(int(server.stdout.readline())) for _ in range(2)]
    server.send_signal(signal.SIGKILL)
    server.wait()
    start = time.monotonic()
    while any(w.is_running() and w.status() != psutil.STATUS_ZOMBIE for w in workers):
        assert time.monotonic() - start < 5, "a worker outlived its server"
        time.sleep(0.05)


def test_a_stale_worker_writes_nothing(tmp_path):
    """A worker on an attempt that is no longer the job's (the server was killed and
    restarted, and queued the job again) is refused at its first write."""
    from scanrig.serve import _rig_job

    job = tmp_path / ("d" * 32)
    job.mkdir()
    (job / "scan.ply").write_bytes(EXAMPLE.read_bytes())
    status = {"state": "queued", "suffix": ".ply", "version": 0, "attempt": "new"}
    (job / "status.json").write_text(json.dumps(status))
    _rig_job(str(job), ScanLimits(), "old")
    assert json.loads((job / "status.json").read_text()) == status
    assert sorted(p.name for p in job.iterdir()) == ["scan.ply", "status.json"]


def test_tidy_removes_what_kills_and_time_left(tmp_path):
    import os

    from scanrig.serve import Jobs

    root = tmp_path / "jobs"
    jobs = Jobs(root, keep_days=30)
    old, fresh, abandoned = (root / name for name in ("a" * 32, "b" * 32, "c" * 32))
    for job, updated in ((old, time.time() - 31 * 86400), (fresh, time.time())):
        job.mkdir()
        (job / "status.json").write_text(json.dumps({"state": "done", "version": 2, "updated": updated}))
    for name in (".scan.rig.glb.x1y2.tmp", "upload.part", "anim-walk-v1.glb", "anim-walk-v2.glb", "scan.rig.glb"):
        (fresh / name).write_bytes(b"x")
    abandoned.mkdir()
    os.utime(abandoned, (time.time() - 7200, time.time() - 7200))
    jobs.tidy()
    assert sorted(p.name for p in root.iterdir()) == [fresh.name]
    assert sorted(p.name for p in fresh.iterdir()) == ["anim-walk-v2.glb", "scan.rig.glb", "status.json"]


def test_a_stopped_server_leaves_no_worker_behind(tmp_path):
    """Stopping the jobs ends every worker process, one still busy included (its job
    would be queued again at the next start)."""
    from scanrig.serve import Jobs

    jobs = Jobs(tmp_path / "jobs")
    jobs.start()
    jobs.edit_pool.submit(time.sleep, 60)
    processes = [p for pool in (jobs.rig_pool, jobs.edit_pool) for p in pool._processes.values()]
    start = time.monotonic()
    jobs.stop(grace_s=1.0)
    assert len(processes) == 2 and not any(p.is_alive() for p in processes)
    assert time.monotonic() - start < 30
