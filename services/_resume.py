"""A consumer's place in its run, left on this host for the process that replaces it.

A featurizer or inference restarted mid-run (by ``afm up``, systemd, a container's
restart policy) would otherwise count the whole run so far as missed
(``*_before_join``), though its predecessor took most of it. Each writes its
:class:`~afm_core.streams.Position` here about once a second and when it stops; its
successor reads it at start and counts only what came after. A position of another run
is ignored, so a stale or foreign file changes nothing; after a SIGKILL the count can
include up to a second its predecessor did take (said in the docs).

The file is local state, not network input: ``$AFM_STATE_DIR``, else
``$XDG_RUNTIME_DIR/modewatch``, else ``/tmp/modewatch-<uid>`` (mode 0700), one file
per instrument and service, replaced atomically.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from pydantic import ValidationError

from afm_core.streams import Position

log = logging.getLogger("afm")


def state_dir() -> Path:
    env = os.environ.get("AFM_STATE_DIR")
    if env:
        return Path(env)
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime:
        return Path(runtime) / "modewatch"
    return Path(tempfile.gettempdir()) / f"modewatch-{os.getuid()}"


class ResumeFile:
    """``load()`` once at start; ``save(position_of)`` as often as you like: it asks
    ``position_of()`` and writes at most every ``every_s`` (or at once with ``force``),
    so a loop that calls it at every chunk builds a Position once a second."""

    def __init__(self, instrument: str, service: str, every_s: float = 1.0) -> None:
        self.path = state_dir() / f"{instrument}.{service}.position.json"
        self.every_s = every_s
        self._last_write = 0.0
        self._last: Position | None = None
        self._warned = False

    def load(self) -> Position | None:
        try:
            return Position.model_validate_json(self.path.read_bytes())
        except FileNotFoundError:
            return None
        except (OSError, ValidationError, ValueError) as exc:
            log.warning("ignoring %s: %s", self.path, exc)
            return None

    def save(self, position_of: Callable[[], Position | None], force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_write < self.every_s:
            return
        position = position_of()
        if position is None or position == self._last:
            return
        self._last_write, self._last = now, position
        try:
            self.path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            tmp = self.path.with_name(self.path.name + f".{os.getpid()}")
            tmp.write_text(position.model_dump_json())
            os.replace(tmp, self.path)
        except OSError as exc:  # a read-only /tmp costs only the honest restart count
            if not self._warned:
                log.warning("cannot keep the run position in %s: %s", self.path, exc)
                self._warned = True
