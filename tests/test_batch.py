"""`scanrig batch`: input collection, failures that do not stop the batch, a killed
worker, and resuming after a crash."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scanrig.batch import collect_inputs, plan, run_batch

pytestmark = pytest.mark.slow  # Dask clusters and worker processes
EXAMPLE = Path(__file__).parents[1] / "examples" / "scan.ply"


def _records(out):
    path = Path(out) / "batch.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _scans(folder, n):
    folder.mkdir(parents=True, exist_ok=True)
    data = EXAMPLE.read_bytes()
    for i in range(n):
        (folder / f"scan{i:02d}.ply").write_bytes(data)
    return folder


def test_inputs_from_files_folders_and_globs(tmp_path):
    _scans(tmp_path / "a" / "deep", 2)
    _scans(tmp_path / "b", 1)
    (tmp_path / "b" / "notes.txt").write_text("not a scan")
    (tmp_path / "a" / "deep" / "sizes.csv").write_text("a table, not a scan")  # a folder search passes it over
    (tmp_path / "a" / "deep" / "looks.usda").write_text("#usda 1.0\n")  # an asset's layer, passed over too
    (tmp_path / "b" / "scan00.rig.glb").write_text("our own output")
    found, missing = collect_inputs([str(tmp_path / "a"), str(tmp_path / "b" / "*.ply"),
                                     str(tmp_path / "nothing.ply"), str(tmp_path / "b" / "scan00.ply")])
    assert [str(rel) for _, rel in found] == ["deep/scan00", "deep/scan01", "scan00"]  # no duplicate
    assert missing == [(str(tmp_path / "nothing.ply"), "file not found")]
    # a glob asks for text clouds by name
    assert [str(rel) for _, rel in collect_inputs([str(tmp_path / "b" / "*.txt")])[0]] == ["notes"]
    # one output name for two scans: each gets its own
    jobs, _ = plan([str(tmp_path / "a" / "deep" / "scan00.ply"), str(tmp_path / "b" / "scan00.ply")],
                   tmp_path / "out", ("json",))
    assert len({job.base for job in jobs}) == 2


def test_a_corrupt_file_fails_alone_and_a_rerun_skips(tmp_path):
    inputs = _scans(tmp_path / "in", 2)
    (inputs / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n")
    (inputs / "empty.obj").write_text("")
    summary = run_batch([str(inputs)], tmp_path / "out", workers=2, progress=False)
    assert sorted(Path(p).name for p in summary["done"]) == ["scan00.ply", "scan01.ply"]
    assert sorted(Path(p).name for p, _ in summary["failed"]) == ["broken.ply", "empty.obj"]
    assert all(reason and "\n" not in reason for _, reason in summary["failed"])
    left = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert left == ["batch.jsonl", "scan00.rig.glb", "scan00.rig.json", "scan01.rig.glb", "scan01.rig.json"]
    rig = json.loads((tmp_path / "out" / "scan00.rig.json").read_text())
    assert len(rig["joints"]) == 21
    again = run_batch([str(inputs)], tmp_path / "out", workers=1, progress=False)
    assert len(again["skipped"]) == 2 and not again["done"] and len(again["failed"]) == 2
    statuses = [r["status"] for r in _records(tmp_path / "out")]
    assert statuses.count("done") == 2 and statuses.count("skipped") == 2 and statuses.count("failed") == 4


def _wait_for(condition, process, timeout=240):
    start = time.monotonic()
    while not condition():
        assert process.poll() is None, "the batch ended early"
        assert time.monotonic() - start < timeout, "timed out"
        time.sleep(0.1)


def _batch_command(inputs, out, workers):
    return [sys.executable, "-m", "scanrig", "batch", str(inputs), "--out", str(out),
            "--workers", str(workers), "--quiet"]


def test_a_killed_worker_loses_no_scan(tmp_path):
    inputs, out = _scans(tmp_path / "in", 6), tmp_path / "out"
    process = subprocess.Popen(_batch_command(inputs, out, 2), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    _wait_for(lambda: any(r["status"] == "done" for r in _records(out)), process)
    victim = next(r["worker_pid"] for r in _records(out) if r["status"] == "done")
    os.kill(victim, signal.SIGKILL)  # mid-run: it is on its next scan by now
    stdout, stderr = process.communicate(timeout=300)
    assert process.returncode == 0, stderr
    done = {r["input"] for r in _records(out) if r["status"] == "done"}
    assert len(done) == 6
    assert not list(out.glob(".*.tmp"))


def test_a_crashed_batch_resumes_where_it_stopped(tmp_path):
    inputs, out = _scans(tmp_path / "in", 8), tmp_path / "out"
    process = subprocess.Popen(_batch_command(inputs, out, 1), stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, start_new_session=True)
    _wait_for(lambda: sum(r["status"] == "done" for r in _records(out)) >= 2, process)
    os.killpg(process.pid, signal.SIGKILL)  # the whole batch, workers too: a crash
    process.wait()
    finished = {r["input"] for r in _records(out) if r["status"] == "done"}
    assert 2 <= len(finished) < 8
    # every scan has both files or none (a temp file may be left by the killed writer)
    for scan in inputs.iterdir():
        present = [(out / f"{scan.stem}.rig.{f}").exists() for f in ("glb", "json")]
        assert present in ([True, True], [False, False], [True, False])
    result = subprocess.run(_batch_command(inputs, out, 2), capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert f"skipped {len(finished)}" in " ".join(result.stdout.split())
    assert all((out / f"scan{i:02d}.rig.json").exists() for i in range(8))
    assert not list(out.glob(".*.tmp"))


def test_batch_command_errors(tmp_path, capsys):
    from scanrig.cli import main

    assert main(["batch", str(tmp_path / "none.ply"), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "none.ply: file not found" in capsys.readouterr().err
    assert main(["batch", str(EXAMPLE), "--out", str(tmp_path / "o"), "--workers", "0"]) == 2
    assert main(["batch", str(EXAMPLE), "--out", str(tmp_path / "o"), "--format", "fbx"]) == 2
    assert main(["batch", str(EXAMPLE), "--out", str(tmp_path / "o"), "--quiet",
                 "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err


def test_batch_on_a_running_cluster(tmp_path):
    from dask.distributed import LocalCluster

    inputs = _scans(tmp_path / "in", 2)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        summary = run_batch([str(inputs)], tmp_path / "out", scheduler=cluster.scheduler_address, progress=False)
    assert len(summary["done"]) == 2 and not summary["failed"]
    assert all(r["status"] == "done" for r in _records(tmp_path / "out"))
