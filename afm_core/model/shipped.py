"""Where the shipped default model lives, readable without torch (the featurizer takes
its points per period from the manifest so that the two agree by default)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

DEFAULT_DIR = Path(__file__).with_name("default")
DEFAULT_MODEL = DEFAULT_DIR / "model.ts"
#: used when no model is shipped (a source checkout before the first training)
FALLBACK_POINTS = 300


def default_manifest() -> dict[str, Any] | None:
    path = DEFAULT_MODEL.with_suffix(".json")
    return json.loads(path.read_text()) if path.exists() else None


def default_points() -> int:
    """Points per period of the shipped model's input."""
    m = default_manifest()
    return int(m["points_per_period"]) if m else FALLBACK_POINTS
