"""The executors: a killed pipeline leaves no pool worker behind; errors come back typed."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from adaptlps.preprocess.executor import Failure, SerialExecutor, make_executor, run_task
from adaptlps.shared.errors import AdaptLPSError, ConfigError, DataError

# A parent that starts a pool of two workers, prints their pids and waits to be killed.
POOL_PARENT = """
import json, os, sys, time
from adaptlps.preprocess.executor import make_executor

with make_executor(2) as pool:
    # Two tasks at once: the pool starts a worker for each.
    list(pool.map(time.sleep, [0.5, 0.5]))
    print(json.dumps(sorted(pool._processes)), flush=True)
    time.sleep(120)
"""

# A parent whose child runs only the watchdog (no prctl): the portable fallback.
WATCHDOG_PARENT = """
import os, subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", f'''
import threading, time
from adaptlps.preprocess import executor
# The parent's pid as the pool passes it: a child that starts late still sees it gone.
threading.Thread(target=executor._watch_parent, args=({os.getpid()},), daemon=True).start()
time.sleep(120)
'''])
print(f"[{child.pid}]", flush=True)
time.sleep(120)
"""


def alive(pid: int) -> bool:
    """The process exists and is not a zombie (an orphan's zombie may wait for a reaper)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
    except OSError:  # pragma: no cover - no /proc
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True


def kill_parent_and_watch(script: str) -> tuple[list[int], list[int]]:
    """Run ``script``, read its children's pids, kill -9 it; (pids, still alive after 5 s)."""
    parent = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(script)], stdout=subprocess.PIPE, text=True
    )
    pids: list[int] = []
    try:
        pids = json.loads(parent.stdout.readline())
        assert pids and all(alive(p) for p in pids)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and any(alive(p) for p in pids):
            time.sleep(0.1)
        return pids, [p for p in pids if alive(p)]
    finally:
        parent.kill()
        parent.wait(10)
        for p in pids:  # leave nothing behind even when the test fails
            if alive(p):
                os.kill(p, signal.SIGKILL)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_pool_workers_die_with_a_killed_parent():
    pids, left = kill_parent_and_watch(POOL_PARENT)
    assert len(pids) == 2
    assert not left, f"workers {left} outlived their parent"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_the_watchdog_alone_ends_an_orphan():
    pids, left = kill_parent_and_watch(WATCHDOG_PARENT)
    assert len(pids) == 1 and not left


def _raise(error):
    raise error


@pytest.mark.parametrize(
    "error", [DataError("d/s/frame 3", "empty scan"), ConfigError("bad key"), AdaptLPSError("x")]
)
def test_task_errors_come_back_as_their_own_type(error):
    result = SerialExecutor().submit(run_task, _raise, error).result()
    assert isinstance(result, Failure)
    with pytest.raises(type(error)) as raised:
        result.raise_()
    assert str(raised.value) == str(error)


def test_one_worker_runs_in_this_process():
    with make_executor(1) as ex:
        assert isinstance(ex, SerialExecutor)
        assert ex.submit(os.getpid).result() == os.getpid()
