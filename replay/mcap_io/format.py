"""What a recording holds: the encodings, each message type's schema, the recorder's
cheap look at a payload (``peek``) and which chunk stream a topic goes to."""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Literal

from afm_core import foxglove_views as views
from afm_core import keys
from afm_core import messages as m

Compression = Literal["none", "lz4", "zstd"]
COMPRESSIONS: tuple[str, ...] = ("none", "lz4", "zstd")
MAGIC = b"\x89MCAP0\r\n"
FRAME_ENCODING = "afm.binary-frame"
JSON_ENCODING = "json"
OPAQUE_ENCODING = "application/octet-stream"
PROFILE = ""  # no MCAP well-known profile fits; the encodings above say what is inside


# --- schemas ----------------------------------------------------------------------------


def schema_for(name: str) -> tuple[str, bytes, str]:
    """(schema encoding, schema data, message encoding) of a message type or a view."""
    view = views.BY_SCHEMA.get(name)
    if view is not None:  # the Foxglove bridge's JSON, its schema titled with its name
        return "jsonschema", json.dumps(view.json_schema(), sort_keys=True).encode(), JSON_ENCODING
    cls = m.BY_SCHEMA[name]
    js = json.dumps(cls.model_json_schema(), sort_keys=True)
    if issubclass(cls, m.BinaryMessage):
        text = f"{m.FRAME_LAYOUT}\nHeader JSON Schema ({name} v{cls.VERSION}):\n{js}\n"
        return FRAME_ENCODING, text.encode(), FRAME_ENCODING
    return "jsonschema", js.encode(), JSON_ENCODING


@dataclass(frozen=True)
class Peek:
    """What the recorder reads of a payload: its type, sequence and publish time."""

    schema: str
    seq: int
    t_ns: int
    run_id: str


def peek(payload: bytes | bytearray | memoryview) -> Peek | None:
    """The header fields of a message of ours, without validating it (None if it is not
    one). A few microseconds: no pydantic, no arrays."""
    try:
        obj = json.loads(bytes(m.raw_header(payload)))
        name = obj["schema_name"]
        if name not in m.BY_SCHEMA:
            return None
        t_ns = int(obj["t_ns"])
        if not 0 <= t_ns < 1 << 63:  # what decode accepts (and fits MCAP's uint64)
            return None
        return Peek(name, int(obj["seq"]), t_ns, str(obj.get("run_id", "")))
    except (ValueError, KeyError, TypeError, OverflowError, RecursionError, struct.error):
        return None  # MessageError is a ValueError


def kind_of(topic: str) -> str:
    """Which chunk stream a topic goes to: ``raw`` (the ADC stream), ``view`` (the views
    beside the recorded messages) or ``other``."""
    if views.is_view_topic(topic):
        return "view"
    try:
        return "raw" if keys.name_of(topic)[1] == keys.RAW else "other"
    except ValueError:
        return "other"
