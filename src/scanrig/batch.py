"""`scanrig batch`: rig many scans on a Dask cluster (cluster.py), resumably.

    OUT/<name>.rig.json, .rig.glb, ...   as `scanrig rig` writes them (JSON last)
    OUT/batch.jsonl                      one JSON line per scan and run: done, skipped, failed

A scan is finished when its `.rig.json` and its other outputs exist; each file is
written to a temp name and renamed, and the JSON comes last, so a crash, a dead worker
or Ctrl-C leaves no partial scan and a re-run skips the finished ones. A scan that
fails never stops the batch; its outputs are removed.
"""
from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import os
import time
from pathlib import Path

from .io import MESH_SUFFIXES, POINT_SUFFIXES, ScanError

LOG_NAME = "batch.jsonl"
SCAN_SUFFIXES = tuple(sorted(set(MESH_SUFFIXES + POINT_SUFFIXES)))
OUTPUT_MARKERS = (".rig.", ".interior.")   # our own outputs are never inputs


@dataclasses.dataclass(frozen=True)
class Job:
    """One scan to rig: where it is, and the output path without its suffix."""
    input: str
    base: str          # OUT/<name>; outputs are base + ".rig.json" etc.
    formats: tuple     # e.g. ("glb", "json")
    preview: bool = False

    def outputs(self) -> list[Path]:
        # the JSON last: it marks the scan finished
        names = [f for f in self.formats if f != "json"] + (["png"] if self.preview else []) + ["json"]
        return [Path(f"{self.base}.rig.{f}") for f in names]

    def finished(self) -> bool:
        return all(p.exists() for p in self.outputs())

    def remove_outputs(self):
        """Its outputs and the temp files a killed writer left (io.atomic_write's names)."""
        for path in self.outputs():
            path.unlink(missing_ok=True)
            for temp in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
                temp.unlink(missing_ok=True)


def collect_inputs(patterns) -> tuple[list[tuple[Path, Path]], list[tuple[str, str]]]:
    """Scans named by files, folders (searched recursively) and glob patterns.

    Returns ([(scan, relative output stem)], [(pattern, reason)] for patterns that
    name no scan). A folder's scans keep their sub-folders in the output."""
    found, missing, seen = [], [], set()

    def add(path: Path, relative: Path):
        key = path.resolve()
        if key not in seen:
            seen.add(key)
            found.append((path, relative))

    for pattern in patterns:
        path = Path(pattern)
        if path.is_dir():
            scans = sorted(p for p in path.rglob("*") if _is_scan(p))
            if not scans:
                missing.append((pattern, "folder holds no scan files (" + " ".join(SCAN_SUFFIXES) + ")"))
            for scan in scans:
                add(scan, scan.relative_to(path).with_suffix(""))
        elif path.exists():
            add(path, Path(path.stem))  # any file: load_scan says why it is not a scan
        elif glob.has_magic(pattern):
            scans = sorted(Path(p) for p in glob.glob(pattern, recursive=True) if _is_scan(Path(p)))
            if not scans:
                missing.append((pattern, "no scan files match"))
            for scan in scans:
                add(scan, Path(scan.stem))
        else:
            missing.append((pattern, "file not found"))
    return found, missing


def _is_scan(path: Path) -> bool:
    return (path.is_file() and path.suffix.lower() in SCAN_SUFFIXES
            and not any(m in path.name for m in OUTPUT_MARKERS) and not path.name.startswith("."))


def plan(patterns, out, formats, preview=False) -> tuple[list[Job], list[tuple[str, str]]]:
    """The jobs for these inputs, and the patterns that name nothing. Two scans with
    one output name get a short hash of their path added, so neither overwrites the
    other."""
    found, missing = collect_inputs(patterns)
    counts = {}
    for _, relative in found:
        counts[relative] = counts.get(relative, 0) + 1
    jobs = []
    for path, relative in found:
        if counts[relative] > 1:
            digest = hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:6]
            relative = relative.with_name(f"{relative.name}-{digest}")
        jobs.append(Job(str(path), str(Path(out) / relative), tuple(formats), preview))
    return jobs, missing


def rig_job(job: Job, options) -> dict:
    """Rig one scan and write its files (runs on a worker). Never raises for a bad
    scan: the result says why it failed, and no output of it is left."""
    from .pipeline import rig

    start = time.perf_counter()
    record = {"input": job.input, "worker_pid": os.getpid()}
    written = []
    job.remove_outputs()  # a half-finished earlier try
    try:
        result = rig(job.input, options)
        Path(job.base).parent.mkdir(parents=True, exist_ok=True)
        for path in job.outputs():
            written.append(result.save(path))
        record.update(status="done", outputs=[str(p) for p in written], units=result.units,
                      low_confidence=result.low_confidence,
                      timings_s={k: round(v, 4) for k, v in result.timings.items()})
    except Exception as error:
        job.remove_outputs()
        if isinstance(error, ScanError):
            reason = str(error)
        elif isinstance(error, OSError):
            reason = f"cannot write output ({error.strerror or error})"
        else:
            reason = f"internal error: {type(error).__name__}: {error}"
        record.update(status="failed", reason=reason)
    record["seconds"] = round(time.perf_counter() - start, 3)
    return record


def _worker_setup():
    """Once per worker process: BLAS on cluster.WORKER_THREADS, the networks loaded
    before the first scan."""
    from .cluster import limit_threads
    from .pipeline import load_models

    limit_threads()
    load_models()


def run_batch(patterns, out, *, formats=("glb", "json"), preview=False, options=None, workers: int = 2,
              scheduler: str | None = None, progress: bool = True) -> dict:
    """Rig every scan the patterns name into `out`, skipping finished ones.

    Returns {"done": [...], "skipped": [...], "failed": [(input, reason)], "seconds": s},
    and appends every result to OUT/batch.jsonl."""
    from tqdm import tqdm

    from .cluster import dask_client, map_unordered
    from .pipeline import RigOptions

    options = options or RigOptions()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    jobs, missing = plan(patterns, out, formats, preview)
    summary = {"done": [], "skipped": [], "failed": list(missing)}
    log = open(out / LOG_NAME, "a")

    def note(record):
        record["time"] = time.strftime("%Y-%m-%dT%H:%M:%S")
        log.write(json.dumps(record) + "\n")
        log.flush()

    try:
        for pattern, reason in missing:
            note({"input": pattern, "status": "failed", "reason": reason})
        pending = []
        for job in jobs:
            if job.finished():
                summary["skipped"].append(job.input)
                note({"input": job.input, "status": "skipped", "outputs": [str(p) for p in job.outputs()]})
            else:
                pending.append(job)
        if pending:
            bar = tqdm(total=len(pending), unit="scan", disable=not progress, dynamic_ncols=True)
            try:
                with dask_client(workers, scheduler, setup=_worker_setup) as client:
                    for job, record, error in map_unordered(client, rig_job, pending, options):
                        if error is not None:  # the task itself died (its worker killed, twice)
                            record = {"input": job.input, "status": "failed",
                                      "reason": f"worker lost: {type(error).__name__}: {error}"}
                            job.remove_outputs()
                        note(record)
                        if record["status"] == "done":
                            summary["done"].append(job.input)
                        else:
                            summary["failed"].append((job.input, record["reason"]))
                        bar.update(1)
            finally:
                bar.close()
    finally:
        log.close()
    summary["seconds"] = time.perf_counter() - start
    return summary


def summary_table(summary) -> str:
    """The end-of-batch table: counts, then one line per failure."""
    lines = [f"{'done':>8} {len(summary['done'])}", f"{'skipped':>8} {len(summary['skipped'])}",
             f"{'failed':>8} {len(summary['failed'])}", f"{'seconds':>8} {summary['seconds']:.1f}"]
    lines += [f"  failed: {name}: {reason}" for name, reason in summary["failed"]]
    return "\n".join(lines)
