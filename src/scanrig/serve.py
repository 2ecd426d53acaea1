"""`scanrig serve`: a web app to rig scans and inspect them in the browser.

    JOBS/<id>/scan.<ext>       the upload, streamed to disk (the user's file name is
                               never a path: only its suffix is used, once checked)
    JOBS/<id>/status.json      state, stage, progress, error, version (atomic writes)
    JOBS/<id>/rig.npz          the rig's arrays (the scan itself is read again from the
                               upload), so that joint corrections recompute the skin
    JOBS/<id>/scan.rig.glb|json|bvh, anim-<motion>-v<version>.glb

    GET    /                                  the page (web/index.html)
    POST   /api/jobs?name=FILE                body: the scan's bytes -> 201 {"id": ...}
    GET    /api/jobs/{id}                     its status
    PUT    /api/jobs/{id}/joints              {"joints": {name: [x, y, z]}} (input frame)
    POST   /api/jobs/{id}/animation?motion=M  bake a bundled clip onto the rig
    GET    /api/jobs/{id}/files/{kind}        glb, json, bvh or anim-<motion>
    DELETE /api/jobs/{id}
    GET    /api/motions

Rigging runs in worker processes (each loads the models once), so memory is bounded by
the number of workers, never by the number of uploads; jobs left queued or running
when the server stopped are resumed when it starts again.
"""
import asyncio
import contextlib
import json
import multiprocessing
import os
import re
import shutil
import time
import uuid
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np

from .cluster import limit_threads
from .conventions import DEFAULT, shipped
from .io import (ARCHIVE_SUFFIXES, MESH_SUFFIXES, POINT_SUFFIXES, SCAN_SUFFIXES, TEXT_HEADER_LINES, USD_SUFFIXES,
                 ScanError, atomic_write, load_scan, number_row)
from .limits import Cancelled, ScanLimits, die_with_parent, format_bytes, run_limited

WEB = Path(__file__).parent / "web"


def three_dir(web_dir=None) -> Path:
    """Where the viewer's three.js is: `web_dir`/node_modules/three, else the package's."""
    return (Path(web_dir) if web_dir else WEB) / "node_modules" / "three"

JOB_ID = re.compile(r"^[0-9a-f]{32}$")
# when each stage of rig() ends: the stage that runs next (the page names it), and how
# far along the job is then
NEXT_STAGE = {"load": ("interior", 0.1), "interior": ("orient", 0.5), "orient": ("segment", 0.6),
              "segment": ("joints", 0.8), "joints": ("skin", 0.85), "skin": ("export", 0.9)}
OUTPUTS = {"glb": "scan.rig.glb", "json": "scan.rig.json", "bvh": "scan.rig.bvh"}
MEDIA = {"glb": "model/gltf-binary", "json": "application/json", "bvh": "text/plain"}


class UploadError(ValueError):
    """An upload refused with a 4xx status and a message for the page."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


# ---------------------------------------------------------------- content checks

def check_content(path: Path, suffix: str) -> str | None:
    """Why the file's bytes are not the type its suffix claims, or None if they are.
    A cheap look at the head (and the size, for binary STL); load_scan judges the rest."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(4096)
    if not head.strip():
        return "the file is empty"
    kind = suffix[1:].upper()
    text = b"\0" not in head
    words = head.decode("latin-1").split()
    if suffix == ".ply":
        ok = head.startswith(b"ply") and b"format " in head
    elif suffix == ".glb":
        ok = head[:4] == b"glTF" and int.from_bytes(head[4:8], "little") == 2
    elif suffix == ".gltf":
        ok = text and head.lstrip().startswith(b"{")
    elif suffix == ".npy":
        ok = head.startswith(b"\x93NUMPY")
    elif suffix == ".pcd":
        ok = text or b"\nDATA " in head  # its header is text, binary data may follow
        ok = ok and any(line.split()[:1] == ["FIELDS"] for line in head.decode("latin-1").splitlines())
    elif suffix in (".las", ".laz"):
        ok = head[:4] == b"LASF"
    elif suffix == ".e57":
        ok = head[:8] == b"ASTM-E57"
    elif suffix in (".3mf",) + ARCHIVE_SUFFIXES:  # zip packages
        ok = head[:4] == b"PK\x03\x04"
    elif suffix == ".fbx":
        ok = head.startswith(b"Kaydara FBX Binary") or (text and b"FBXHeaderExtension" in head)
    elif suffix == ".dae":
        ok = text and b"<COLLADA" in head
    elif suffix in USD_SUFFIXES:  # a zip package, crate (binary) or text layer
        ok = head[:4] == b"PK\x03\x04" if suffix == ".usdz" else head.startswith((b"PXR-USDC", b"#usda"))
    elif suffix == ".stl":
        triangles = int.from_bytes(head[80:84], "little") if size >= 84 else -1
        ok = (text and head.lstrip().lower().startswith(b"solid")) or size == 84 + 50 * triangles
    elif suffix == ".off":
        ok = text and bool(words) and words[0].endswith("OFF")
    elif suffix == ".obj":
        tokens = {"v", "vn", "vt", "f", "o", "g", "s", "mtllib", "usemtl", "l", "vp", "#"}
        lines = [l.split()[0] for l in head.decode("latin-1").splitlines() if l.strip()][:-1] or words[:1]
        ok = text and bool(lines) and all(t in tokens or t.startswith("#") for t in lines)
    else:  # a text point cloud: rows of numbers after its header lines, as load_scan reads them
        rows = [line.strip() for line in head.decode("latin-1").splitlines()[:-1] if line.strip()] or words[:1]
        numeric = [number_row(row, "," if "," in row else None) for row in rows]
        ok = text and any(numeric[:TEXT_HEADER_LINES + 1]) and all(numeric[numeric.index(True):])
    return None if ok else f"the file's content is not {'an' if kind[0] in 'AEIOS' else 'a'} {kind} file"


def display_name(name: str) -> str:
    """The upload's name for the page and downloads: letters, digits, . _ - only."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name).name).strip("._") or "scan"
    return stem[:80]


# ---------------------------------------------------------------- the workers' side

def _status(job: Path) -> dict:
    try:
        return json.loads((job / "status.json").read_text())
    except (OSError, ValueError):
        return {}


class Stale(Exception):
    """A worker's attempt at a job that was deleted or handed to a newer attempt (after a
    restart): it must write nothing more."""


def _superseded(job: Path, status: dict, attempt: str | None) -> bool:
    """Whether `attempt` is no longer the job's own (None: a write outside any attempt)."""
    return attempt is not None and (not job.is_dir() or status.get("attempt") != attempt)


def _fence(job: Path, attempt: str | None) -> dict:
    """The job's status; Stale when `attempt` is no longer the job's own."""
    status = _status(job)
    if _superseded(job, status, attempt):
        raise Stale()
    return status


def _set_status(job: Path, fence: str | None = None, **fields) -> dict:
    """Update the job's status (a worker passes its attempt as `fence`)."""
    if not job.is_dir():  # deleted meanwhile: never bring it back
        return {}
    status = {**_fence(job, fence), **fields, "updated": time.time()}
    with atomic_write(job / "status.json", "w") as f:
        json.dump(status, f)
    return status


def _worker_init(server: int):
    from .pipeline import load_models

    die_with_parent(server)  # a killed server leaves no worker writing into its jobs

    limit_threads()  # the processes are the parallelism
    load_models()


def _noop():
    return None


STATE_ARRAYS = ("joints", "confidence", "up", "facing", "centers", "radii", "labels", "probabilities")


def _save_outputs(job: Path, result, attempt: str | None = None) -> None:
    """The files and the rig's state, each written only while `attempt` is the job's own."""
    for kind, name in OUTPUTS.items():
        _fence(job, attempt)
        if not job.is_dir():  # deleted while it was rigged
            return
        result.save(job / name)
    arrays = {name: getattr(result, name) for name in STATE_ARRAYS if getattr(result, name) is not None}
    meta = {"units": result.units, "timings": result.timings, "up_from": result.up_from, "skeleton": result.skeleton}
    _fence(job, attempt)
    with atomic_write(job / "rig.npz", "wb") as f:  # without the weights: an edit recomputes them
        np.savez(f, rotation=result.frame.rotation, origin=result.frame.origin, scale=result.frame.scale,
                 meta=np.array(json.dumps(meta)), **arrays)


def _load_rig(job: Path):
    """The rig as `_save_outputs` left it; the scan is read again from the upload (the
    same cleaning gives the same arrays) rather than stored a second time."""
    from .orient import CanonicalFrame
    from .pipeline import Rig

    path = job / "rig.npz"
    if not path.exists():
        raise ValueError("this job was rigged by an older scanrig; upload the scan again to correct it")
    with np.load(path, allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    meta = json.loads(str(arrays.pop("meta")))
    frame = CanonicalFrame(arrays.pop("rotation"), arrays.pop("origin"), float(arrays.pop("scale")))
    scan = load_scan(job / f"scan{_status(job)['suffix']}")
    return Rig(scan=scan, frame=frame, units=meta["units"], timings=meta["timings"], up_from=meta["up_from"],
               skeleton=meta["skeleton"], source=scan.source, **arrays)


def _rig_job(job_dir: str, limits: ScanLimits, attempt: str) -> None:
    """Rig the job's scan within `limits` (from a worker process: the rigging itself runs
    in a child that is killed when it goes over a limit or the job is deleted); the
    outcome goes to its status. Every write is fenced by `attempt`."""
    job = Path(job_dir)
    try:
        _set_status(job, attempt, state="running", stage="load", progress=0.02, started=time.time())
        run_limited(_rig_and_save, job_dir, limits, attempt, limits=limits,
                    cancelled=lambda: _superseded(job, _status(job), attempt))
    except (Cancelled, Stale):
        return
    except ScanError as error:
        _finish_failed(job, attempt, str(error))
    except Exception as error:  # a bug, still one line for the page
        _finish_failed(job, attempt, f"internal error: {type(error).__name__}: {error}")


def _finish_failed(job: Path, attempt: str, error: str) -> None:
    with contextlib.suppress(Stale):
        _set_status(job, attempt, state="failed", error=error, finished=time.time())


def _rig_and_save(job_dir: str, limits: ScanLimits, attempt: str) -> None:
    from .pipeline import rig

    job = Path(job_dir)
    status = _status(job)
    result = rig(job / f"scan{status['suffix']}", skeleton=status.get("skeleton", DEFAULT), limits=limits,
                 progress=lambda ended: _stage_ended(job, attempt, ended))
    _set_status(job, attempt, stage="export", progress=0.95)
    _save_outputs(job, result, attempt)
    _set_status(job, attempt, **_rig_summary(result), state="done", stage="done", progress=1.0,
                version=_status(job).get("version", 0) + 1, finished=time.time())


def _stage_ended(job: Path, attempt: str, ended: str) -> None:
    stage, fraction = NEXT_STAGE.get(ended, ("export", 0.9))
    _set_status(job, attempt, stage=stage, progress=fraction)


def _rig_summary(result) -> dict:
    """What the page shows of a rig: its JSON's units, joints, parents, confidence,
    timings, the joints a person should check (confidence under LOW_CONFIDENCE) and the
    files the scan names that were not with it (a zipped OBJ's texture)."""
    rig_json = result.to_json()
    return {**{k: rig_json[k] for k in ("units", "joints", "parents", "confidence", "timings_s")},
            "low_confidence": result.low_confidence, "missing_files": list(result.scan.missing_files)}


def _edit_job(job_dir: str, moved: dict) -> str | None:
    """Move joints and recompute the skin and files; returns an error message or None."""
    job = Path(job_dir)
    try:
        result = _load_rig(job).with_joints(moved)
    except (ValueError, ScanError) as error:
        return str(error)
    _save_outputs(job, result)
    _set_status(job, **_rig_summary(result), version=_status(job).get("version", 0) + 1)
    return None


def _animate_job(job_dir: str, motion: str, target: str) -> None:
    from .animate import MOTIONS, animate

    animate(Path(job_dir) / OUTPUTS["glb"], MOTIONS / f"{motion}.bvh", target)


def motions() -> list[str]:
    from .animate import MOTIONS

    return sorted(p.stem for p in MOTIONS.glob("*.bvh"))


# ---------------------------------------------------------------- the server's side

class Jobs:
    """The jobs folder and the worker pools: `rig` for uploads (FIFO), `edit` (one
    process) for joint corrections and animations, so that they never wait behind a
    queue of uploads."""

    def __init__(self, root, workers: int = 1, limits: ScanLimits = ScanLimits(), keep_days: float = 30):
        self.root = Path(root)
        self.limits = limits
        self.keep_days = keep_days   # jobs not touched for longer are removed; 0 keeps them all
        self.root.mkdir(parents=True, exist_ok=True)
        self.workers = max(1, workers)
        self.queue: list[str] = []   # ids sent to the rig pool, in order, not yet finished
        self.deleted: set[str] = set()  # deleted while a worker was on them: removed again when it ends
        self.editing: set[str] = set()  # ids with a correction or an animation under way
        self.rig_pool = self.edit_pool = None

    def tidy(self):
        """Remove what a kill or time left behind: expired jobs, folders that never got a
        status, temp files and interrupted uploads, animations of older versions."""
        for job in list(self.root.iterdir()):
            status = _status(job)
            if not job.is_dir() or job.name in self.queue or job.name in self.editing:
                continue
            expired = self.keep_days and time.time() - status.get("updated", 0) > self.keep_days * 86400
            abandoned = not status and time.time() - job.stat().st_mtime > 3600  # not an upload under way
            if abandoned or expired:
                shutil.rmtree(job, ignore_errors=True)
                continue
            for path in job.iterdir():
                stale = path.name.startswith(".") and path.name.endswith(".tmp") or path.name == "upload.part"
                anim = re.fullmatch(r"anim-.+-v(\d+)\.glb", path.name)
                if stale or (anim and int(anim.group(1)) != status.get("version")):
                    path.unlink(missing_ok=True)

    def start(self):
        context = multiprocessing.get_context("spawn")  # no fork of a threaded server
        self.rig_pool = self._rig_pool()
        self.edit_pool = ProcessPoolExecutor(1, mp_context=context, initializer=die_with_parent,
                                             initargs=(os.getpid(),))
        for _ in range(self.workers):  # start the workers and load their models now
            self.rig_pool.submit(_noop)
        self.tidy()
        for job in sorted(self.root.iterdir(), key=lambda p: _status(p).get("created", 0)):
            if _status(job).get("state") in ("queued", "running"):  # the server stopped mid-way
                _set_status(job, state="queued", stage="queued", progress=0.0)
                self.submit(job.name)

    def _rig_pool(self):
        return ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_worker_init, initargs=(os.getpid(),))

    def stop(self, grace_s: float = 5.0):
        """Cancel what is queued, give a running job `grace_s` to end, then end the
        workers: none outlives the server (a job cut short is queued again at the next
        start). Without the wait, a stopped server left its workers behind."""
        pools = [pool for pool in (self.rig_pool, self.edit_pool) if pool is not None]
        # the pools' processes (Python 3.14 has terminate_workers(); 3.11 has no public handle)
        processes = [process for pool in pools for process in list((pool._processes or {}).values())]
        # and the threads that reap them, which shutdown() forgets
        reapers = [thread for pool in pools if (thread := getattr(pool, "_executor_manager_thread", None))]
        for pool in pools:
            pool.shutdown(wait=False, cancel_futures=True)
        deadline = time.monotonic() + grace_s
        for process in processes:
            process.join(max(0.0, deadline - time.monotonic()))
            if process.is_alive():
                process.terminate()
                process.join(5.0)
            if process.is_alive():  # SIGTERM can land while a spawned worker still starts up
                process.kill()
                process.join(5.0)
        for thread in reapers:  # it waits on the workers too: until it is done, a dead one can look alive
            thread.join(5.0)

    def path(self, job_id: str) -> Path:
        """The job's folder; KeyError for an id that is malformed or unknown."""
        if not JOB_ID.match(job_id) or not (self.root / job_id / "status.json").exists():
            raise KeyError(job_id)
        return self.root / job_id

    def create(self) -> tuple[str, Path]:
        job_id = uuid.uuid4().hex
        job = self.root / job_id
        job.mkdir()
        return job_id, job

    def submit(self, job_id: str):
        """Queue the job for a rig worker, as a new attempt: a worker still on an older
        one (a server killed without its workers) can write nothing more."""
        attempt = uuid.uuid4().hex
        _set_status(self.root / job_id, attempt=attempt)
        self.queue.append(job_id)
        pool = self.rig_pool
        future = asyncio.get_running_loop().run_in_executor(pool, _rig_job, str(self.root / job_id), self.limits,
                                                            attempt)
        future.add_done_callback(lambda f: self._finished(job_id, f, pool))

    def _finished(self, job_id, future, pool):
        if job_id in self.queue:
            self.queue.remove(job_id)
        if self._remove_if_deleted(job_id):
            return
        error = None if future.cancelled() else future.exception()
        if isinstance(error, BrokenProcessPool):
            # a worker died (killed, out of memory): its own job fails, the others retry
            job = self.root / job_id
            if not job.exists():
                return
            if _status(job).get("state") == "running":
                _set_status(job, state="failed", error="the rigging process died (out of memory?)")
            else:
                if pool is self.rig_pool:  # the first of its jobs to report: a new pool
                    pool.shutdown(wait=False, cancel_futures=True)
                    self.rig_pool = self._rig_pool()
                self.submit(job_id)

    def status(self, job_id: str) -> dict:
        status = _status(self.path(job_id))
        if status.get("state") == "queued" and job_id in self.queue:
            ahead = self.queue[:self.queue.index(job_id)]
            status["position"] = sum(_status(self.root / j).get("state") == "queued" for j in ahead)
        return {"id": job_id, **status}

    async def run_edit(self, job_id: str, function, *args):
        self.editing.add(job_id)
        try:
            return await asyncio.get_running_loop().run_in_executor(self.edit_pool, function, *args)
        finally:
            self.editing.discard(job_id)
            if job_id not in self.queue:
                self._remove_if_deleted(job_id)

    def _remove_if_deleted(self, job_id: str) -> bool:
        """After a worker is done with a job: when the job was deleted meanwhile, what
        the worker wrote before it stopped goes too. Returns whether it was deleted."""
        if job_id not in self.deleted:
            return False
        self.deleted.discard(job_id)
        shutil.rmtree(self.root / job_id, ignore_errors=True)
        return True

    def delete(self, job_id: str):
        """Remove the job now; a worker busy on it stops within a poll (its rigging
        is cancelled) and whatever it wrote meanwhile is removed when it ends."""
        job = self.path(job_id)
        if job_id in self.queue or job_id in self.editing:
            self.deleted.add(job_id)
        shutil.rmtree(job, ignore_errors=True)


def create_app(jobs_dir, *, limits: ScanLimits = ScanLimits(), workers: int = 1, token: str | None = None,
               web_dir=None, keep_days: float = 30):
    """The FastAPI application (uvicorn runs it). An upload over limits.max_bytes is
    refused as it streams in; each job is rigged within `limits`. A request that
    changes state must come from the page's own origin (a browser says where a request
    comes from: another site's form or script is refused). With a `token`, every
    request but the static assets needs it: the page's URL carries it once
    (`/?token=...`, kept in a same-site cookie), API clients send `Authorization:
    Bearer <token>`. three.js comes from `web_dir`/node_modules/three when given, else
    from the package (a wheel ships it; a checkout has it after `npm ci`)."""
    from fastapi import FastAPI, Request
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import FileResponse, JSONResponse, Response
    from fastapi.staticfiles import StaticFiles
    from starlette.exceptions import HTTPException
    from starlette.requests import ClientDisconnect

    jobs = Jobs(jobs_dir, workers, limits, keep_days)
    max_upload = limits.max_bytes

    @contextlib.asynccontextmanager
    async def lifespan(app):
        jobs.start()
        tidier = asyncio.create_task(_every(3600, jobs.tidy))
        yield
        tidier.cancel()
        jobs.stop()

    app = FastAPI(title="scanrig", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)
    app.state.jobs = jobs

    @app.middleware("http")
    async def guard(request: Request, call_next):
        refusal = _refusal(request, token)
        if refusal is not None:
            return JSONResponse({"error": refusal[1]}, status_code=refusal[0])
        response = await call_next(request)
        if token is not None and request.query_params.get("token") == token:
            response.set_cookie(TOKEN_COOKIE, token, httponly=True, samesite="strict")
        return response
    app.mount("/static", StaticFiles(directory=WEB / "static"), name="static")
    app.mount("/vendor/three", StaticFiles(directory=three_dir(web_dir), check_dir=False), name="three")

    @app.exception_handler(UploadError)
    async def refused(request, error: UploadError):
        return JSONResponse({"error": str(error)}, status_code=error.status)

    def job_path(job_id):
        try:
            return jobs.path(job_id)
        except KeyError:
            raise UploadError(404, "no such job (it may have been deleted)") from None

    @app.get("/")
    async def index():
        return FileResponse(WEB / "static" / "index.html")

    @app.get("/favicon.ico")
    async def favicon():
        return Response(status_code=204)

    @app.get("/api/motions")
    async def list_motions():
        return {"motions": motions()}

    @app.get("/api/skeletons")
    async def list_skeletons():
        return {"skeletons": shipped()}

    @app.get("/api/formats")
    async def list_formats():  # what the page's file picker offers: what load_scan reads
        return {"meshes": list(MESH_SUFFIXES), "points": list(POINT_SUFFIXES), "archives": list(ARCHIVE_SUFFIXES)}

    @app.post("/api/jobs", status_code=201)
    async def upload(request: Request, name: str = "", skeleton: str = DEFAULT):
        suffix = Path(name).suffix.lower()
        if suffix not in SCAN_SUFFIXES:
            raise UploadError(415, f"unsupported file type {suffix or '(none)'}; use one of {' '.join(SCAN_SUFFIXES)}")
        if skeleton not in shipped():  # names only: a path would read the server's files
            raise UploadError(400, f"unknown skeleton {skeleton!r}; use one of {', '.join(shipped())}")
        declared = request.headers.get("content-length")
        if declared and declared.isdigit() and int(declared) > max_upload:
            raise UploadError(413, f"the file is over the {format_bytes(max_upload)} upload limit")
        job_id, job = jobs.create()
        part = job / "upload.part"
        size = 0
        try:
            with open(part, "wb") as f:  # streamed: never the whole file in memory
                async for chunk in request.stream():
                    size += len(chunk)
                    if size > max_upload:
                        raise UploadError(413, f"the file is over the {format_bytes(max_upload)} upload limit")
                    f.write(chunk)
            problem = "the file is empty" if size == 0 else check_content(part, suffix)
            if problem:
                raise UploadError(415 if size else 400, problem)
        except ClientDisconnect:
            shutil.rmtree(job, ignore_errors=True)
            raise UploadError(400, "the upload was interrupted") from None
        except BaseException:
            shutil.rmtree(job, ignore_errors=True)
            raise
        part.rename(job / f"scan{suffix}")
        _set_status(job, state="queued", stage="queued", progress=0.0, name=display_name(name),
                    suffix=suffix, size=size, created=time.time(), version=0, skeleton=skeleton)
        jobs.submit(job_id)
        return jobs.status(job_id)

    @app.get("/api/jobs/{job_id}")
    async def status(job_id: str):
        job_path(job_id)
        return jobs.status(job_id)

    @app.put("/api/jobs/{job_id}/joints")
    async def move_joints(job_id: str, request: Request):
        job = job_path(job_id)
        if _status(job).get("state") != "done":
            raise UploadError(409, "the rig is not ready yet")
        try:
            body = await request.json()
            moved = {str(k): [float(x) for x in v] for k, v in body["joints"].items()}
            if not moved or any(len(v) != 3 for v in moved.values()):
                raise ValueError
        except (ValueError, KeyError, TypeError, AttributeError):
            raise UploadError(400, 'send {"joints": {"name": [x, y, z], ...}}') from None
        problem = await jobs.run_edit(job_id, _edit_job, str(job), moved)
        if problem:
            raise UploadError(400, problem)
        return jobs.status(job_id)

    @app.post("/api/jobs/{job_id}/animation")
    async def animation(job_id: str, motion: str):
        job = job_path(job_id)
        status = _status(job)
        if status.get("state") != "done":
            raise UploadError(409, "the rig is not ready yet")
        if motion not in motions():
            raise UploadError(404, f"no bundled motion {motion!r}; there are {', '.join(motions())}")
        target = job / f"anim-{motion}-v{status['version']}.glb"
        if not target.exists():
            await jobs.run_edit(job_id, _animate_job, str(job), motion, str(target))
        return {"url": f"/api/jobs/{job_id}/files/anim-{motion}?v={status['version']}"}

    @app.get("/api/jobs/{job_id}/files/{kind}")
    async def download(job_id: str, kind: str):
        job = job_path(job_id)
        status = _status(job)
        stem = Path(status.get("name", "scan")).stem
        if kind in OUTPUTS:
            path, filename, media = job / OUTPUTS[kind], f"{stem}.rig.{kind}", MEDIA[kind]
        elif kind.startswith("anim-") and kind[5:] in motions():
            path = job / f"{kind}-v{status.get('version')}.glb"
            filename, media = f"{stem}.{kind}.glb", MEDIA["glb"]
        else:
            raise UploadError(404, f"no file {kind!r}; there are glb, json, bvh and anim-<motion>")
        if status.get("state") != "done" or not path.exists():
            raise UploadError(404, "the file is not ready")
        return FileResponse(path, media_type=media, filename=filename,
                            headers={"Cache-Control": "no-store"})

    @app.delete("/api/jobs/{job_id}")
    async def delete(job_id: str):
        job_path(job_id)
        jobs.delete(job_id)
        return {"deleted": job_id}

    @app.exception_handler(HTTPException)
    async def http_error(request, error: HTTPException):
        return JSONResponse({"error": str(error.detail)}, status_code=error.status_code)

    @app.exception_handler(RequestValidationError)
    async def bad_request(request, error: RequestValidationError):
        first = error.errors()[0] if error.errors() else {}
        where = ".".join(str(x) for x in first.get("loc", ()))
        return JSONResponse({"error": f"bad request: {where}: {first.get('msg', 'invalid')}"}, status_code=400)

    return app


async def _every(seconds: float, function):
    while True:
        await asyncio.sleep(seconds)
        function()


TOKEN_COOKIE = "scanrig_token"
STATE_CHANGING = {"POST", "PUT", "PATCH", "DELETE"}


def _refusal(request, token: str | None) -> tuple[int, str] | None:
    """(status, message) when a request is refused, else None."""
    import hmac
    from urllib.parse import urlsplit

    if token is not None and not request.url.path.startswith(("/static/", "/vendor/")):
        given = (request.cookies.get(TOKEN_COOKIE) or request.query_params.get("token")
                 or request.headers.get("authorization", "").removeprefix("Bearer ").strip())
        if not hmac.compare_digest(given.encode(), token.encode()):
            return 401, "this server needs its token: open the address it printed, or send Authorization: Bearer TOKEN"
    if request.method in STATE_CHANGING:
        site = request.headers.get("sec-fetch-site")
        origin = request.headers.get("origin")
        if (site is not None and site not in ("same-origin", "none")) or \
                (origin is not None and urlsplit(origin).netloc != request.headers.get("host")):
            return 403, "refused: the request comes from another site"
    return None


def serve(host: str = "127.0.0.1", port: int = 8000, *, jobs_dir="scanrig-jobs", limits: ScanLimits = ScanLimits(),
          workers: int = 1, token: str | None = None, web_dir=None, keep_days: float = 30) -> None:
    """Run the web app until Ctrl-C. Beyond this machine (a host other than a loopback
    address) it always needs a token: `token`, or a random one it prints."""
    import ipaddress
    import secrets
    import socket

    import uvicorn

    loopback = host == "localhost" or (host.replace(".", "").isdigit() and ipaddress.ip_address(host).is_loopback)
    if not loopback and token is None:
        token = secrets.token_urlsafe(16)

    if not (three_dir(web_dir) / "build" / "three.module.js").exists():
        raise ScanError(f"the viewer's three.js is not in {three_dir(web_dir)}: give --web-dir DIR, a folder holding "
                        f"a copy of {WEB / 'package.json'} and package-lock.json where `npm ci` ran")
    try:  # a clear line now rather than uvicorn's log after start-up
        with socket.create_server((host, port)):
            pass
    except OSError as error:
        raise ScanError(f"cannot listen on {host}:{port} ({(error.strerror or str(error)).split(' (')[0].lower()})") from None
    app = create_app(jobs_dir, limits=limits, workers=workers, token=token, web_dir=web_dir, keep_days=keep_days)
    address = f"http://{host}:{port}/" + (f"?token={token}" if token else "")
    if not loopback:
        print(f"scanrig: warning: {host} is reachable from other machines; anyone with the token can use "
              "this server (plain HTTP: put it behind TLS on an untrusted network)", flush=True)
    print(f"scanrig: serving on {address} (jobs in {Path(jobs_dir).resolve()})", flush=True)
    uvicorn.run(app, host=host, port=port, log_level="warning")
