"""What the integration tests share: waiting for a condition, and service processes
whose stderr goes to a file."""

from __future__ import annotations

import contextlib
import subprocess
import tempfile
import time
from collections.abc import Callable


def poll(
    predicate: Callable[[], bool],
    timeout: float,
    interval: float = 0.05,
    lock: contextlib.AbstractContextManager | None = None,
) -> bool:
    """Whether ``predicate()`` comes true within ``timeout`` seconds, asked every
    ``interval`` (under ``lock`` when given: the state a subscriber's thread writes)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with lock if lock is not None else contextlib.nullcontext():
            if predicate():
                return True
        time.sleep(interval)
    return False


def spawn(cmd: list[str], stdout=subprocess.PIPE) -> subprocess.Popen:
    """A service process; stderr to a file (``log_of``): a pipe nobody reads fills at
    64 KiB and blocks the service mid-write, which looks like a hang on stop (seen once:
    fpga_sim did not exit in 20 s of SIGTERM)."""
    log = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 (closed with the process)
    p = subprocess.Popen(cmd, stdout=stdout, stderr=log, text=True)
    p.log = log
    return p


def log_of(p: subprocess.Popen) -> str:
    """Everything the process wrote to stderr so far."""
    p.log.seek(0)
    return p.log.read()
