"""Per-scan limits, one set for `scanrig batch` and `scanrig serve`.

Sizes are checked before the heavy work: the file's bytes before it is read (or
downloaded), a PLY's counts from its header, the points and faces as soon as they are
read. Time and memory are enforced while a scan is rigged: `run_limited` runs the work
in a helper process forked from the worker (the models it loaded come along,
copy-on-write), which is killed when a scan runs over, when the caller cancels it, or
when the worker itself dies.
"""
from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import faulthandler
import os
import signal
import threading
import time
import warnings
from collections.abc import Callable

from .errors import ScanError

POLL_S = 0.05  # how often the child's time, memory and cancellation are looked at


@dataclasses.dataclass(frozen=True)
class ScanLimits:
    """What one scan may use. Point clouds cost the most: surface samples of the example
    scan took 21 s and 1.3 GB at 0.5 M points, 50 s and 4.7 GB at 2 M, on one core. The
    defaults let through every body scan we know of and refuse a 25 M-point cloud
    before it holds a worker for many minutes."""
    max_bytes: int = 1 << 30          # the scan's file
    max_faces: int = 20_000_000       # a mesh's
    max_points: int = 3_000_000       # a point cloud's
    max_seconds: float = 300.0        # rigging one scan, its outputs written
    # the memory of the process rigging it that is its own (USS: not the pages it still
    # shares with its worker, the models among them), read in under a millisecond
    max_memory: int = 8 << 30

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
    """`function(*args)` in this process's helper child, killed when the call runs over
    `limits.max_seconds` or `limits.max_memory`, or as soon as `cancelled()` is true.

    Returns what it returns; re-raises what it raises (both pickled, so `function` is a
    module-level function). Raises LimitError when it went over a limit, Cancelled when
    cancelled, and ScanError when the child died on its own (a crash, the kernel's OOM
    killer). The helper is forked at the first call and serves the calls after it
    (a fork per scan cost 10 % of a batch's throughput: fresh memory for every scan);
    a killed one is forked again at the next call. Calls from several threads take
    turns. Where fork is not available (Windows) the work runs in this process, its
    sizes checked only."""
    if not hasattr(os, "fork"):
        return function(*args)
    import psutil

    global _helper
    with _helper_lock:
        if _helper is None or not _helper.alive():
            _helper = _Helper()
        helper, start = _helper, time.monotonic()
        try:
            helper.connection.send((function, args))
            watched = psutil.Process(helper.pid)
            while not helper.connection.poll(POLL_S):
                if time.monotonic() - start > limits.max_seconds:
                    raise LimitError(f"took over the limit of {limits.max_seconds:g} s")
                with contextlib.suppress(psutil.Error):
                    if watched.memory_full_info().uss > limits.max_memory:
                        raise LimitError(f"needed over the memory limit of {format_bytes(limits.max_memory)}")
                if cancelled is not None and cancelled():
                    raise Cancelled()
            outcome, value = helper.connection.recv()
        except (EOFError, OSError):  # the child died on its own
            _helper = None
            raise ScanError(f"the process rigging it died ({helper.stop()}; out of memory?)") from None
        except BaseException:  # over a limit, cancelled, or interrupted: the child goes, now
            _helper = None
            helper.stop()
            raise
    if outcome == "error":
        raise value
    return value


class _Helper:
    """A child forked from this process (it has the models this process loaded) that
    runs the calls sent to it, one at a time."""

    def __init__(self):
        import multiprocessing

        self.connection, theirs = multiprocessing.Pipe()
        parent = os.getpid()
        with warnings.catch_warnings():  # Python >= 3.12 warns about fork in a threaded process
            warnings.simplefilter("ignore", DeprecationWarning)
            self.pid = os.fork()
        if self.pid == 0:
            self.connection.close()
            die_with_parent(parent)
            faulthandler.disable()  # a crash is reported by the parent, in one line
            _serve(theirs)
        theirs.close()

    def alive(self) -> bool:
        return os.waitpid(self.pid, os.WNOHANG) == (0, 0)

    def stop(self) -> str:
        """Kill it (when still running) and reap it; returns how it ended."""
        self.connection.close()
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, signal.SIGKILL)
        _, status = os.waitpid(self.pid, 0)
        code = os.waitstatus_to_exitcode(status)
        return f"signal {signal.Signals(-code).name}" if code < 0 else f"exit status {code}"


_helper: _Helper | None = None
_helper_lock = threading.Lock()


def _serve(connection):
    """The helper's loop: run each call sent, send back its outcome; leave, without
    cleanup, when the parent closes its end."""
    while True:
        try:
            function, args = connection.recv()
        except (EOFError, OSError):
            os._exit(0)
        try:
            payload = ("done", function(*args))
        except BaseException as error:  # everything goes back to the parent, which decides
            payload = ("error", error)
        try:
            connection.send(payload)
        except Exception:  # an unpicklable result or exception: its words are enough
            connection.send(("error", RuntimeError(f"{type(payload[1]).__name__}: {payload[1]}")))


def die_with_parent(parent: int) -> None:
    """Linux: the kernel kills this process when the thread that started it ends (with
    its process: a killed worker or server leaves nothing rigging on). Elsewhere the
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
