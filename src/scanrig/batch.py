"""`scanrig batch`: rig many scans on a Dask cluster (cluster.py), resumably.

    OUT/<name>.rig.json, .rig.glb, ...   as `scanrig rig` writes them (JSON last)
    OUT/batch.jsonl                      one JSON line per scan and run: done, skipped, failed

Inputs and OUT are local paths or fsspec URLs (storage.py): each worker reads its scan
and writes its outputs itself, so the cluster needs no shared disk. A scan is finished
when its `.rig.json` and its other outputs exist; each file is written atomically and
the JSON comes last, so a crash, a dead worker or Ctrl-C leaves no partial scan and a
re-run skips the finished ones. Each scan is rigged within RigOptions.limits (a child
process killed when it runs over: limits.py). A scan that fails never stops the
batch; its outputs are removed and its reason logged.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import PurePosixPath

from . import storage
from .export import ExportOptions
from .io import NOT_SEARCHED, SCAN_SUFFIXES, ScanError
from .limits import run_limited

LOG_NAME = "batch.jsonl"
OUTPUT_MARKERS = (".rig.", ".interior.")   # our own outputs are never inputs
NOTHING_FOUND = {"missing": "file not found", "glob": "no scan files match",
                 "folder": "folder holds no scan files (" + " ".join(sorted(set(SCAN_SUFFIXES) - set(NOT_SEARCHED)))
                 + ")"}


@dataclasses.dataclass(frozen=True)
class Job:
    """One scan to rig: its name (a path or a URL), and the output name without its
    suffix."""
    input: str
    base: str          # OUT/<name>; outputs are base + ".rig.json" etc.
    formats: tuple     # e.g. ("glb", "json")
    preview: bool = False
    export: ExportOptions = ExportOptions()

    def outputs(self) -> list[str]:
        # the JSON last: it marks the scan finished
        names = [f for f in self.formats if f != "json"] + (["png"] if self.preview else []) + ["json"]
        return [f"{self.base}.rig.{f}" for f in names]

    def finished(self, existing: set[str]) -> bool:
        """existing: storage.listing(OUT)"""
        return all(name in existing for name in self.outputs())

    def remove_outputs(self):
        for name in self.outputs():
            storage.remove(name)


def collect_inputs(patterns) -> tuple[list[tuple[str, PurePosixPath]], list[tuple[str, str]]]:
    """Scans named by files, folders (searched recursively) and glob patterns, local or
    URLs.

    Returns ([(scan, relative output stem)], [(pattern, reason)] for patterns that
    name no scan). A folder's scans keep their sub-folders in the output; a file named
    on its own is taken whatever its suffix (load_scan says why it is not a scan)."""
    found, missing, seen = [], [], set()
    for pattern in patterns:
        files, kind = storage.find(pattern)
        scans = files if kind == "file" else [(n, r) for n, r in files if _is_scan(r.name, kind == "folder")]
        if not scans:
            missing.append((pattern, NOTHING_FOUND[kind]))
        for name, relative in scans:
            key = name if storage.is_url(name) else os.path.realpath(name)
            if key not in seen:
                seen.add(key)
                found.append((name, relative.with_suffix("")))
    return found, missing


def _is_scan(name: str, in_folder: bool = False) -> bool:
    suffix = PurePosixPath(name).suffix.lower()
    return (suffix in SCAN_SUFFIXES and not (in_folder and suffix in NOT_SEARCHED)
            and not any(m in name for m in OUTPUT_MARKERS) and not name.startswith("."))


def plan(patterns, out, formats, preview=False, export=ExportOptions()) -> tuple[list[Job], list[tuple[str, str]]]:
    """The jobs for these inputs, and the patterns that name nothing (two scans with
    one output name: see `apart`)."""
    found, missing = collect_inputs(patterns)
    stems = apart([name for name, _ in found], [str(relative) for _, relative in found])
    jobs = [Job(name, storage.join(str(out), stem), tuple(formats), preview, export)
            for (name, _), stem in zip(found, stems)]
    return jobs, missing


def apart(names, stems) -> list[str]:
    """The output stems of the scans `names`, a short hash of the scan's name added to
    each stem that more than one of them shares (scan.ply and scan.obj, or two folders'
    scan.ply, into one folder), so that neither overwrites the other."""
    counts = {}
    for stem in stems:
        counts[stem] = counts.get(stem, 0) + 1
    return [f"{stem}-{hashlib.sha1(name.encode()).hexdigest()[:6]}" if counts[stem] > 1 else stem
            for name, stem in zip(names, stems)]


def rig_files(source: str, outputs: list[str], options, export=ExportOptions()) -> dict:
    """Rig the scan `source` and write each of `outputs` (`.json`, `.glb`, `.bvh`,
    `.png`; paths or URLs) in that order. Returns what the log keeps of the rig."""
    from .pipeline import rig

    with storage.local_copy(source, options.limits) as path:
        result = rig(path, options)
    for name in outputs:
        with storage.writer(name) as local:
            result.save(local, export)
    return {"units": result.units, "low_confidence": result.low_confidence,
            "missing_files": list(result.scan.missing_files),
            "timings_s": {k: round(v, 4) for k, v in result.timings.items()}}


def rig_job(job: Job, options) -> dict:
    """Rig one scan within options.limits and write its files (runs on a worker). Never
    raises for a bad scan: the result says why it failed, and no output of it is left."""
    start = time.perf_counter()
    record = {"input": job.input, "worker_pid": os.getpid()}
    job.remove_outputs()  # a half-finished earlier try
    try:
        record.update(run_limited(rig_files, job.input, job.outputs(), options, job.export, limits=options.limits),
                      status="done", outputs=job.outputs())
    except Exception as error:
        job.remove_outputs()
        record.update(status="failed", reason=failure_reason(error))
    record["seconds"] = round(time.perf_counter() - start, 3)
    return record


def failure_reason(error: Exception) -> str:
    """One line for the log and the summary."""
    if isinstance(error, ScanError):
        return str(error)
    if isinstance(error, OSError):
        return f"cannot read or write ({error.strerror or error})"
    return f"internal error: {type(error).__name__}: {error}"


def _worker_setup():
    """Once per worker process: BLAS on cluster.WORKER_THREADS, the networks loaded
    before the first scan."""
    from .cluster import limit_threads
    from .pipeline import load_models

    limit_threads()
    load_models()


def run_batch(patterns, out, *, formats=("glb", "json"), preview=False, options=None, workers: int = 2,
              scheduler: str | None = None, progress: bool = True, export=ExportOptions()) -> dict:
    """Rig every scan the patterns name into `out`, skipping finished ones.

    Returns {"done": [...], "skipped": [...], "failed": [(input, reason)], "seconds": s},
    and appends every result to OUT/batch.jsonl."""
    from tqdm import tqdm

    from .cluster import dask_client, map_unordered
    from .pipeline import RigOptions

    options = options or RigOptions()
    out = str(out)
    start = time.perf_counter()
    jobs, missing = plan(patterns, out, formats, preview, export)
    summary = {"done": [], "skipped": [], "failed": list(missing)}
    log_name = storage.join(out, LOG_NAME)
    # a local log grows as the scans finish; an object store has no append, so the
    # run's lines go up at its end
    local_log, unsent = storage.is_local(log_name), []

    def note(record):
        record["time"] = time.strftime("%Y-%m-%dT%H:%M:%S")
        line = json.dumps(record) + "\n"
        if local_log:
            storage.append_text(log_name, line)
        else:
            unsent.append(line)

    try:
        for pattern, reason in missing:
            note({"input": pattern, "status": "failed", "reason": reason})
        pending, existing = [], storage.listing(out)
        for job in jobs:
            if job.finished(existing):
                summary["skipped"].append(job.input)
                note({"input": job.input, "status": "skipped", "outputs": job.outputs()})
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
        if unsent:
            storage.append_text(log_name, "".join(unsent))
    summary["seconds"] = time.perf_counter() - start
    return summary


def summary_table(summary) -> str:
    """The end-of-batch table: counts, then one line per failure."""
    lines = [f"{'done':>8} {len(summary['done'])}", f"{'skipped':>8} {len(summary['skipped'])}",
             f"{'failed':>8} {len(summary['failed'])}", f"{'seconds':>8} {summary['seconds']:.1f}"]
    lines += [f"  failed: {name}: {reason}" for name, reason in summary["failed"]]
    return "\n".join(lines)
