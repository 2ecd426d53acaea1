"""limits.run_limited: the work's result or error comes back; going over time or
memory, a cancel, or a crash stops it at once, with a one-line reason."""
import os
import signal
import time

import numpy as np
import pytest

from scanrig.io import ScanError
from scanrig.limits import Cancelled, LimitError, ScanLimits, run_limited

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="limits are enforced where fork exists")
LIMITS = ScanLimits(max_seconds=2.0, max_memory=400 << 20)


def _pid_and_sum(values):
    return os.getpid(), sum(values)


def _refuse():
    raise ScanError("not a body")


def _sleep(seconds):
    time.sleep(seconds)


def _grow():
    blocks = []
    for _ in range(100):  # 100 x 40 MB, touched, so that it is resident
        blocks.append(np.ones(5 << 20))
        time.sleep(0.01)
    return len(blocks)


def _crash():
    os.kill(os.getpid(), signal.SIGSEGV)


def test_the_work_runs_in_a_child_and_its_result_comes_back():
    pid, total = run_limited(_pid_and_sum, [1, 2, 3], limits=LIMITS)
    assert total == 6 and pid != os.getpid()
    assert run_limited(_pid_and_sum, [4], limits=LIMITS) == (pid, 4)  # the same helper serves the next call
    with pytest.raises(LimitError):
        run_limited(_sleep, 30, limits=ScanLimits(max_seconds=0.2))
    again, _ = run_limited(_pid_and_sum, [], limits=LIMITS)  # a new helper after the kill
    assert again != pid


def test_its_error_comes_back_as_it_was_raised():
    with pytest.raises(ScanError, match="not a body"):
        run_limited(_refuse, limits=LIMITS)


@pytest.mark.parametrize("work, args, message", [
    (_sleep, (30,), "took over the limit of 0.5 s"),
    (_grow, (), "needed over the memory limit of 400 MB"),
])
def test_going_over_a_limit_stops_the_work_at_once(work, args, message):
    start = time.monotonic()
    with pytest.raises(LimitError, match=message):
        run_limited(work, *args, limits=ScanLimits(max_seconds=0.5 if work is _sleep else 30, max_memory=400 << 20))
    assert time.monotonic() - start < 5


def test_a_cancel_stops_the_work_within_a_poll():
    asked = time.monotonic() + 0.3
    start = time.monotonic()
    with pytest.raises(Cancelled):
        run_limited(_sleep, 30, limits=LIMITS, cancelled=lambda: time.monotonic() > asked)
    assert time.monotonic() - start < 1.5


def test_a_crash_of_the_child_is_a_one_line_error():
    with pytest.raises(ScanError, match="died .signal SIGSEGV"):
        run_limited(_crash, limits=LIMITS)
