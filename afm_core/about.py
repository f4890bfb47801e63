"""What a result says about where it came from: the software that made it (every
RunStart, ``afm --version``) and the machine it was measured on (every benchmark)."""

from __future__ import annotations

import os
import platform
from importlib.metadata import PackageNotFoundError, version


def software_version() -> str:
    """The installed modewatch's version ("0+unknown" when run from an uninstalled tree)."""
    try:
        return version("modewatch")
    except PackageNotFoundError:
        return "0+unknown"


def machine() -> dict:
    """CPUs, numba's threads, Python and the processor: beside every benchmark's numbers."""
    import numba

    return {
        "cpus": os.cpu_count(),
        "numba_threads": numba.get_num_threads(),
        "python": platform.python_version(),
        "processor": platform.machine(),
    }
