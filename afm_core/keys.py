"""Key expressions: ``afm/<instrument>/<name>``. No other module spells a key.

| name | payload | who publishes |
|---|---|---|
| raw | binary RawChunk: int16 ADC counts | fpga_sim |
| truth | JSON Truth, one per sweep step (simulation only) | fpga_sim |
| run/start, run/stop | JSON RunStart / RunStop | fpga_sim |
| control | JSON ControlRequest -> ControlReply (a queryable) | fpga_sim answers |
| state | any query -> JSON ControlReply, read only (a queryable) | fpga_sim answers |
| drive | JSON DriveRequest (none: a read) -> DriveReply, while scanning (a queryable) | fpga_sim |
| periods | binary PeriodScalars: every period of a chunk | featurizer |
| windows | binary PeriodWindows: u and u-dot of every k-th period | featurizer |
| pred | binary Forecast: the next period forecast after each analysed window | inference |
| modes | JSON Modes: mode 2 and 3 flags of every analysed window, in batches | inference |
| alerts | JSON Alert: a debounced onset or clear of mode 2 or 3 | inference |
| status/<service> | JSON Status, every second | every service |
"""

from __future__ import annotations

import re

PREFIX = "afm"
RAW = "raw"
TRUTH = "truth"
RUN_START = "run/start"
RUN_STOP = "run/stop"
CONTROL = "control"
STATE = "state"  # read only: access rules can allow it where they deny control
DRIVE = "drive"  # the drive frequency alone: access rules allow it apart from control
PERIODS = "periods"
WINDOWS = "windows"
PRED = "pred"
MODES = "modes"
ALERTS = "alerts"
STATUS = "status"

#: the message schema each key carries (every status/<service> carries afm.Status; the
#: control and state queryables answer with afm.ControlReply). Binary ones are frames
#: (afm_core/messages.py: "AFMB", header JSON, arrays, checksum); the rest JSON
SCHEMAS = {
    RAW: "afm.RawChunk",
    TRUTH: "afm.Truth",
    RUN_START: "afm.RunStart",
    RUN_STOP: "afm.RunStop",
    CONTROL: "afm.ControlReply",
    STATE: "afm.ControlReply",
    DRIVE: "afm.DriveReply",
    PERIODS: "afm.PeriodScalars",
    WINDOWS: "afm.PeriodWindows",
    PRED: "afm.Forecast",
    MODES: "afm.Modes",
    ALERTS: "afm.Alert",
    STATUS: "afm.Status",
}
BINARY = frozenset({RAW, PERIODS, WINDOWS, PRED})

DEFAULT_INSTRUMENT = "sim0"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def check_instrument(instrument: str) -> str:
    """An instrument name is one key chunk: letters, digits, '_', '.', '-' (no '/', '*')."""
    if not _NAME.match(instrument):
        raise ValueError(
            f"instrument name {instrument!r} must be 1-64 of letters, digits, '_', '.', '-' "
            "and start with a letter or digit"
        )
    return instrument


def key(instrument: str, name: str) -> str:
    """The key of ``name`` (one of this module's names) for ``instrument``."""
    return f"{PREFIX}/{check_instrument(instrument)}/{name}"


def status(instrument: str, service: str) -> str:
    return key(instrument, f"{STATUS}/{service}")


def everything(instrument: str) -> str:
    """All keys of one instrument (what the recorder records)."""
    return key(instrument, "**")


def name_of(key_expr: str) -> tuple[str, str]:
    """(instrument, name) of a concrete key; ValueError if it is not one of ours."""
    parts = str(key_expr).split("/", 2)
    if len(parts) != 3 or parts[0] != PREFIX:
        raise ValueError(f"not an {PREFIX}/<instrument>/<name> key: {key_expr!r}")
    return parts[1], parts[2]


def schema_of(key_expr: str) -> tuple[str, bool] | None:
    """(schema name, binary frame?) of what a concrete key carries; None for a key not
    ours or a name this table does not know."""
    try:
        name = name_of(key_expr)[1]
    except ValueError:
        return None
    top = STATUS if name.startswith(STATUS + "/") else name
    schema = SCHEMAS.get(top)
    return None if schema is None else (schema, top in BINARY)
