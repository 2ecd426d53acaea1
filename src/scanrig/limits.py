"""Per-scan limits, one set for `scanrig batch` and `scanrig serve`.

Sizes are checked before the heavy work: the file's bytes before it is read (or
downloaded), a PLY's counts from its header, the points and faces as soon as they are
read. Time and memory are enforced while a scan is rigged: `run_limited` runs the work
in a child process forked from the worker (the models it loaded come along,
copy-on-write) and kills it when it runs over, when the caller cancels it, or when the
worker itself dies.
"""
from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import faulthandler
import os
import pickle
import select
import signal
import time
from collections.abc import Callable

from .errors import ScanError

POLL_S = 0.05  # how often the child's time, memory and cancellation are looked at


@dataclasses.dataclass(frozen=True)
class ScanLimits:
    """What one scan may use. A 2M-point cloud takes about 50 s and 4.7 GB on one core
    (benchmarks/limits.py): the defaults let through every body scan we know of and
    stop a 25M-point cloud before it holds a worker for many minutes."""
    max_bytes: int = 1 << 30          # the scan's file
    max_faces: int = 20_000_000       # a mesh's
    max_points: int = 3_000_000       # a point cloud's
    max_seconds: float = 300.0        # rigging one scan, its outputs written
    max_memory: int = 8 << 30         # resident bytes of the process rigging it

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not value > 0:  # NaN too
                raise ScanError(f"the limit {field.name.replace('_', '-')} must be positive, not {value}")

    def check_bytes(self, size: int) -> None:
        if size > self.max_bytes:
            raise LimitError(f"the file's {format_bytes(size)} is over the limit of {format_bytes(self.max_bytes)}")

    def check_points(self, count: int) -> None:
        if count > self.max_points:
            raise LimitError(f"{count:,} points is over the limit of {self.max_points:,}")

    def check_faces(self, count: int) -> None:
        if count > self.max_faces:
            raise LimitError(f"{count:,} faces is over the limit of {self.max_faces:,}")


class LimitError(ScanError):
    """A scan over one of its limits; the message names the limit."""


class Cancelled(Exception):
    """The caller cancelled the work (run_limited's `cancelled` said so)."""


def run_limited(function: Callable, *args, limits: ScanLimits, cancelled: Callable[[], bool] | None = None):
    """`function(*args)` in a child process, killed when it runs over `limits.max_seconds`
    or `limits.max_memory`, or as soon as `cancelled()` is true.

    Returns what it returns; re-raises what it raises (both pickled back). Raises
    LimitError when it went over a limit, Cancelled when cancelled, and ScanError when
    the child died on its own (a crash, the kernel's OOM killer). Where fork is not
    available (Windows) the work runs in this process, its sizes checked only."""
    if not hasattr(os, "fork"):
        return function(*args)
    import psutil

    readable, writable = os.pipe()
    parent = os.getpid()
    pid = os.fork()
    if pid == 0:  # the child: do the work, send the outcome, leave without cleanup
        os.close(readable)
        _die_with(parent)
        _child(writable, function, args)
    os.close(writable)
    start, data, status = time.monotonic(), [], None
    try:
        watched = psutil.Process(pid)
        while True:
            ready, _, _ = select.select([readable], [], [], POLL_S)
            if ready:
                chunk = os.read(readable, 1 << 20)
                if not chunk:  # the child closed its end: it is done
                    break
                data.append(chunk)
                continue
            if time.monotonic() - start > limits.max_seconds:
                raise LimitError(f"took over the limit of {limits.max_seconds:g} s")
            with contextlib.suppress(psutil.Error):
                if watched.memory_info().rss > limits.max_memory:
                    raise LimitError(f"needed over the memory limit of {format_bytes(limits.max_memory)}")
            if cancelled is not None and cancelled():
                raise Cancelled()
        _, status = os.waitpid(pid, 0)
    finally:
        os.close(readable)
        if status is None:  # stopped early: the child goes, now
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
    if not data:
        reason = (f"signal {signal.Signals(-os.waitstatus_to_exitcode(status)).name}"
                  if os.WIFSIGNALED(status) else f"exit status {os.waitstatus_to_exitcode(status)}")
        raise ScanError(f"the process rigging it died ({reason}; out of memory?)")
    outcome, value = pickle.loads(b"".join(data))
    if outcome == "error":
        raise value
    return value


def _child(writable: int, function, args):
    faulthandler.disable()  # a crash is reported by the parent, in one line
    try:
        payload = ("done", function(*args))
    except BaseException as error:  # everything goes back to the parent, which decides
        payload = ("error", error)
    try:
        data = pickle.dumps(payload)
    except Exception:  # an unpicklable result or exception: its words are enough
        value = payload[1]
        data = pickle.dumps(("error", RuntimeError(f"{type(value).__name__}: {value}")))
    with open(writable, "wb") as pipe:
        pipe.write(data)
    os._exit(0)


def _die_with(parent: int) -> None:
    """Linux: the kernel kills this child when the thread that forked it ends (with its
    process: a killed worker or server leaves no child rigging on). Elsewhere the
    parent's own kill on leaving run_limited is all there is."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent was gone before prctl took hold
        os._exit(1)


def format_bytes(n: int) -> str:
    """A size for a message: '1 GB', '300 MB', '12 bytes'."""
    for unit in ("bytes", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:g} {unit}" if unit == "bytes" else f"{n:.3g} {unit}"
        n /= 1024
