"""Fuzzing every place a payload crosses into a service: the codec, the featurizer and
inference nodes and their service loops, the control queryable, the alert client, the
status line, the recorder and the MCAP readers.

What each proves: no exception other than the documented one escapes, every bad payload
is counted exactly once under its reason, and good payloads around bad ones come out
exactly as they would without them (nothing lost, nothing silently repaired).
"""

from __future__ import annotations

import json
import math
import queue
import struct
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from afm_core import keys
from afm_core import messages as m
from afm_core.client import AlertClient
from afm_core.features.node import FeaturizerConfig, FeaturizerNode
from afm_core.inference import InferenceConfig, InferenceNode
from replay import mcap_io
from tests.unit.test_inference import build_tiny_model
from tests.unit.test_inference import windows_payload as inference_windows_payload
from tests.unit.test_messages import raw_chunk

# extreme values overflow float arithmetic on purpose (inf and NaN in arrays are data)
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

#: every reason ``messages.decode`` gives
CODEC_REASONS = {
    "bad_magic",
    "truncated",
    "bad_json",
    "unknown_schema",
    "unknown_version",
    "bad_header",
    "bad_arrays",
    "wrong_length",
    "unexpected_type",
    "corrupt",
}


def fuzz(n: int):
    """Hypothesis settings: ``n`` examples, no deadline (a loaded machine), no database."""
    return settings(
        max_examples=n,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    )


# --- one valid message of every type ---------------------------------------------------


def _env(seq: int = 0, run_id: str = "r1") -> dict:
    return dict(instrument="sim0", run_id=run_id, seq=seq, t_ns=1_000 + seq)


def _raw(n: int):
    return raw_chunk(n + 1, seq=0, t_ns=1_000, first_sample=0)


def _scalars(n: int):
    msg = m.PeriodScalars.make(
        **_env(),
        source_seq=0,
        n_periods=n,
        sample_rate_hz=250e6,
        harmonic_orders=[1, 2, 6, 17],
        cut="drive_phase",
    )
    f32 = np.linspace(0, 1, n, dtype=np.float32)
    return msg, {
        "period_index": np.arange(n),
        "start_sample": np.arange(n) * 1506.0,
        "drive_frequency_hz": np.full(n, 166e3),
        "amplitude_nm": f32,
        "min_deflection_nm": f32,
        "mean_deflection_nm": f32,
        "harmonics_nm": np.ones((n, 4), np.float32),
    }


def _windows(n: int):
    msg = m.PeriodWindows.make(
        **_env(), source_seq=0, n_windows=n, points_per_period=16, thin=10, derivative="test"
    )
    return msg, {
        "period_index": np.arange(n) * 10,
        "start_sample": np.arange(n) * 15060.0,
        "drive_frequency_hz": np.full(n, 166e3),
        "windows": np.ones((n, 2, 16), np.float32),
    }


def _forecast(n: int):
    msg = m.Forecast.make(**_env(), n_windows=n, points_per_period=16, method="t", model="t")
    return msg, {
        "period_index": np.arange(n),
        "drive_frequency_hz": np.full(n, 166e3),
        "source_seq": np.zeros(n, np.int64),
        "forecast": np.zeros((n, 2, 16), np.float32),
    }


def _flags(n: int) -> m.ModeFlags:
    return m.ModeFlags(
        probability={"qrnn": [0.5] * n},
        active={"qrnn": [False] * n},
        threshold={"qrnn": 0.5},
        alert_source="qrnn",
        units=[0],
        activation=[[0.1]] * n,
    )


def _modes(n: int):
    n += 1
    return m.Modes.make(
        **_env(),
        n_windows=n,
        period_index=list(range(n)),
        drive_frequency_hz=[166e3] * n,
        source_seq=[0] * n,
        source_t_ns=[0] * n,
        raw_seq=[0] * n,
        mode2=_flags(n),
        mode3=_flags(n),
        forecast_nrmse=[None] * n,
        forecast_lag_periods=[None] * n,
        rule="r",
        model="t",
    ), None


def _alert(n: int):
    return m.Alert.make(
        **_env(),
        mode=2,
        transition="onset",
        cause="debounced",
        drive_frequency_hz=166e3,
        period_index=n,
        confirmed_period_index=n + 3,
        window_t_ns=5,
        probability=0.9,
        probabilities={"qrnn": 0.9},
        source="qrnn",
        debounce_windows=3,
        threshold_on={"qrnn": 0.5},
        threshold_off={"qrnn": 0.45},
        rule="r",
    ), None


def _status(n: int):
    return m.Status.make(
        **_env(), service="x", state="running", uptime_s=1.0, counters={"n": n}
    ), None


def _run_start(n: int):
    return m.RunStart.make(
        **_env(), software_version="1", sample_rate_hz=250e6, chunk_samples=1024, config={"n": n}
    ), None


def _run_stop(n: int):
    return m.RunStop.make(**_env(), status="completed", chunks=n, samples=1024 * n), None


def _truth(n: int):
    return m.Truth.make(
        **_env(),
        step=n,
        direction=1,
        repeat=0,
        first_sample=0,
        n_samples=1024,
        drive_frequency_hz=166e3,
        omega=1.0,
        rms_q_nm=[1.0, 0.1, 0.01],
        ratio_q2=0.1,
        ratio_q3=0.01,
        amplitude_nm=10.0,
        min_gap_nm=0.5,
        indentation_nm=0.0,
        period=1,
        mode2_active=False,
        mode3_active=False,
        rule="r",
    ), None


BUILDERS = (
    _raw,
    _scalars,
    _windows,
    _forecast,
    _modes,
    _alert,
    _status,
    _run_start,
    _run_stop,
    _truth,
)


def test_there_is_a_builder_for_every_message_type() -> None:
    """The fuzzers below start from a valid encoding of every type the codec knows."""
    assert {type(b(1)[0]) for b in BUILDERS} == set(m.BY_SCHEMA.values())


# --- payload strategies ----------------------------------------------------------------

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats()
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner),
    max_leaves=6,
)
#: sizes and offsets a header may declare: small, negative, at int64's edges and beyond
sizes = st.integers(-3, 40) | st.sampled_from(
    [2**31, 2**32 + 1, 2**62, 2**62 + 1, 2**63 - 1, 2**63, 2**64, 10**30]
)


def _split(payload: bytes) -> tuple[dict, bytes]:
    """(header, data block) of a binary frame."""
    (hlen,) = struct.unpack_from("<I", payload, 4)
    data_start = -(-(8 + hlen) // 8) * 8
    return json.loads(payload[8 : 8 + hlen]), payload[data_start:-8]


def _frame(header: dict, data: bytes) -> bytes:
    """A binary frame of this header and data block (the codec's layout)."""
    raw = json.dumps(header).encode()
    pad = -(-(8 + len(raw)) // 8) * 8 - 8 - len(raw)
    body = m.MAGIC + struct.pack("<I", len(raw)) + raw + b"\0" * pad + data
    return bytes(m.seal(bytearray(body) + bytearray(8)))  # sealed: the reason is structural


def _reencode(payload: bytes, header: dict) -> bytes:
    if payload[:4] == m.MAGIC:
        return _frame(header, _split(payload)[1])
    return json.dumps(header).encode()


def _header(payload: bytes) -> dict:
    return _split(payload)[0] if payload[:4] == m.MAGIC else json.loads(payload)


def valid(builders=BUILDERS, largest: int = 4):
    """Valid encodings of messages of these types, of up to ``largest`` items."""
    return st.builds(
        lambda make, n: bytes(m.encode(*make(n))),
        st.sampled_from(builders),
        st.integers(0, largest),
    )


@st.composite
def truncated(draw, source=None):
    """A valid payload cut short by at least one byte."""
    payload = draw(valid() if source is None else source)
    return payload[: draw(st.integers(0, len(payload) - 1))]


@st.composite
def flipped(draw, source=None):
    """A valid payload with one to four bytes changed."""
    b = bytearray(draw(valid() if source is None else source))
    for _ in range(draw(st.integers(1, 4))):
        b[draw(st.integers(0, len(b) - 1))] ^= draw(st.integers(1, 255))
    return bytes(b)


@st.composite
def header_edited(draw, source=None):
    """A valid payload whose JSON header has one field replaced, added or removed, or
    (binary frames) one array spec's name, dtype, shape, offset or nbytes changed."""
    payload = draw(valid() if source is None else source)
    h = _header(payload)
    kind = draw(st.sampled_from(["field", "new", "drop", "schema", "version", "spec", "specs"]))
    if kind == "spec" and h.get("arrays"):
        spec = h["arrays"][draw(st.integers(0, len(h["arrays"]) - 1))]
        key = draw(st.sampled_from(["name", "dtype", "shape", "offset", "nbytes"]))
        spec[key] = draw(
            {
                "name": st.text(max_size=12) | st.sampled_from(sorted(m.PeriodWindows.ARRAYS)),
                "dtype": st.sampled_from(["<i2", "<i8", "<f4", "<f8", ">f4", "|u1", "<U5", "O"]),
                "shape": st.lists(sizes, max_size=3),
                "offset": sizes,
                "nbytes": sizes,
            }[key]
            | json_values
        )
    elif kind == "specs" and "arrays" in h:
        specs = h["arrays"]
        if specs and draw(st.booleans()):
            specs.append(dict(specs[draw(st.integers(0, len(specs) - 1))]))  # twice
        elif specs:
            specs.pop(draw(st.integers(0, len(specs) - 1)))
    elif kind == "schema":
        h["schema_name"] = draw(st.sampled_from(sorted(m.BY_SCHEMA)) | json_values)
    elif kind == "version":
        h["schema_version"] = draw(json_values)
    elif kind == "drop":
        h.pop(draw(st.sampled_from(sorted(h))))
    elif kind == "new":
        h[draw(st.text(max_size=8))] = draw(json_values)
    else:
        h[draw(st.sampled_from(sorted(h)))] = draw(json_values | sizes)
    return _reencode(payload, h)


#: hand-made payloads no random walk is likely to find
CRAFTED = [
    b"",
    b"{",
    b"AFMB",
    b"AFMB\xff\xff\xff\xff",
    m.MAGIC + struct.pack("<I", 2) + b"{}" + b"\0" * 6,
    b'{"a":' + b"[" * 100_000 + b"]" * 100_000 + b"}",  # deeper than Python's recursion
    b'{"schema_name":"afm.Status","schema_version":1,"x":' + b"7" * 5000 + b"}",  # > 4300 digits
    b'{"schema_name":"afm.Status","schema_version":1,"seq":1e999,"t_ns":0}',
    b'{"schema_name":"afm.Status","schema_version":1,"seq":0,"t_ns":-1}',
    b'{"schema_name":"afm.Status","schema_version":1,"seq":0,"t_ns":' + b"9" * 30 + b"}",
    b'{"schema_name":"afm.Status","schema_version":1,"seq":NaN,"t_ns":Infinity}',
    b'\xef\xbb\xbf{"schema_name":"afm.Status"}',
    '{"schema_name":"afm.Status"}'.encode("utf-16"),
    b'{"schema_name":"afm.RawChunk","schema_version":1}',
    b'{"schema_name":"afm.Status","schema_version":true}',
]


@st.composite
def peekable(draw):
    """JSON with a real schema name and a seq and t_ns of any JSON value (what the
    recorder reads before it writes)."""
    obj = {
        "schema_name": draw(st.sampled_from(sorted(m.BY_SCHEMA))),
        "schema_version": 1,
        "seq": draw(json_values | sizes),
        "t_ns": draw(json_values | sizes),
    }
    return json.dumps(obj).encode()


@st.composite
def huge_shapes(draw):
    """A frame whose header declares sizes at or beyond int64, consistent or not."""
    make = draw(st.sampled_from([_raw, _scalars, _windows, _forecast]))
    payload = bytes(m.encode(*make(draw(st.integers(0, 2)))))
    h, data = _split(payload)
    big = draw(sizes)
    field = {
        "afm.RawChunk": "n_samples",
        "afm.PeriodScalars": "n_periods",
    }.get(h["schema_name"], draw(st.sampled_from(["n_windows", "points_per_period"])))
    h[field] = big
    spec = h["arrays"][-1]
    spec["shape"] = [big if s == -1 else s for s in draw(st.sampled_from([[big], [0, 2, -1]]))]
    if field in ("n_samples", "n_periods", "n_windows"):
        for s in h["arrays"]:
            s["shape"][0] = big
    item = np.dtype(m.BY_SCHEMA[h["schema_name"]].ARRAYS[spec["name"]]).itemsize
    spec["nbytes"] = draw(st.sampled_from([0, 16, item * abs(big), (item * big) % 2**64]))
    return _frame(h, data)


garbage = (
    st.binary(max_size=64)
    | st.sampled_from(CRAFTED)
    | truncated()
    | flipped()
    | header_edited()
    | peekable()
    | huge_shapes()
    | json_values.map(lambda v: json.dumps(v).encode())
)
any_payload = valid() | garbage


def rejection(payload: bytes, expect: type[m.Message] | None = None) -> str | None:
    """The codec's reason for refusing ``payload``, or None if it decodes; only
    MessageError may come out of decode, with one of its documented reasons."""
    try:
        m.decode(payload, expect=expect)
    except m.MessageError as exc:
        assert exc.reason in CODEC_REASONS, exc
        return exc.reason
    return None


def _round_trips(d: m.Decoded) -> None:
    """A decoded message is whole: its arrays are what its header says, and it encodes
    back to the same message."""
    msg = d.msg
    if isinstance(msg, m.BinaryMessage):
        want = msg.shapes()
        assert set(d.arrays) == set(msg.ARRAYS)
        for name, a in d.arrays.items():
            assert a.dtype == np.dtype(msg.ARRAYS[name]) and a.shape == want[name]
    back = m.decode(m.encode(msg, d.arrays or None))
    assert back.msg.model_dump(exclude={"arrays"}) == msg.model_dump(exclude={"arrays"})
    for name, a in d.arrays.items():
        np.testing.assert_array_equal(back.arrays[name], a)


# --- the codec -------------------------------------------------------------------------


@fuzz(300)
@given(any_payload, st.sampled_from([None, *m.BY_SCHEMA.values()]))
def test_decode_raises_only_message_error_on_any_bytes(payload, expect) -> None:
    """On any bytes, decode either raises MessageError with a known reason or returns a
    message of the expected type whose arrays match its header and that round-trips."""
    try:
        d = m.decode(payload, expect=expect)
    except m.MessageError as exc:
        assert exc.reason in CODEC_REASONS, exc
        return
    assert expect is None or isinstance(d.msg, expect)
    _round_trips(d)


@fuzz(200)
@given(st.sampled_from(BUILDERS), st.integers(0, 4), st.data())
def test_a_truncated_payload_is_always_rejected(make, n, data) -> None:
    """Cutting a payload anywhere before the end of its last array (or of its JSON) is
    a rejection, as 'truncated' (or 'bad_magic' inside the magic) for frames."""
    payload = bytes(m.encode(*make(n)))
    if payload[:4] == m.MAGIC:
        h, _ = _split(payload)
        data_start = len(payload) - len(_split(payload)[1])
        need = data_start + max(s["offset"] + s["nbytes"] for s in h["arrays"])
        cut = data.draw(st.integers(0, need - 1))
        assert rejection(payload[:cut]) in {"truncated", "bad_magic"}
    else:
        cut = data.draw(st.integers(0, len(payload) - 1))
        assert rejection(payload[:cut]) in {"bad_json", "bad_magic"}


@fuzz(150)
@given(header_edited(valid(BUILDERS[:4])) | huge_shapes())
def test_array_specs_that_do_not_match_the_body_are_rejected(payload) -> None:
    """A frame whose array specs were changed in name, dtype, shape or size (or declare
    sizes past int64) decodes only if the specs still describe the body exactly."""
    h, data = _split(payload)
    reason = rejection(payload)
    if reason is not None:
        return
    d = m.decode(payload)
    _round_trips(d)
    specs = {s["name"]: s for s in h["arrays"]}
    assert len(specs) == len(h["arrays"]) == len(d.msg.ARRAYS)
    for name, dtype in d.msg.ARRAYS.items():
        s = specs[name]
        assert s["dtype"] == dtype
        assert s["nbytes"] == math.prod(s["shape"]) * np.dtype(dtype).itemsize
        assert s["offset"] >= 0 and s["offset"] + s["nbytes"] <= len(data)


def test_the_crafted_payloads_are_rejected_with_their_reason() -> None:
    """Deep nesting, 5000-digit ints, seq or t_ns beyond int64, sizes past int64 and an
    array declared twice are MessageErrors (the first ones once escaped decode as
    RecursionError, ValueError or OverflowError, or later the inference node)."""
    assert rejection(CRAFTED[5]) == "bad_json"
    assert rejection(CRAFTED[6]) == "bad_json"
    big_t = bytearray(m.encode(*_status(0)))
    status = json.loads(big_t)
    status["t_ns"] = 2**63
    assert rejection(json.dumps(status).encode()) == "bad_header"
    status["t_ns"] = 2**63 - 1
    assert rejection(json.dumps(status).encode()) is None
    status["seq"] = 2**63
    assert rejection(json.dumps(status).encode()) == "bad_header"
    h, data = _split(bytes(m.encode(*_raw(3))))
    h["n_samples"], h["arrays"][0]["shape"], h["arrays"][0]["nbytes"] = 10**30, [10**30], 8
    assert rejection(_frame(h, data)) == "bad_arrays"
    h, data = _split(bytes(m.encode(*_windows(0))))
    h["points_per_period"], h["arrays"][3]["shape"] = 2**62, [0, 2, 2**62]
    assert rejection(_frame(h, data)) == "bad_arrays"
    h, data = _split(bytes(m.encode(*_raw(3))))
    h["arrays"].append(dict(h["arrays"][0]))
    assert rejection(_frame(h, data)) == "bad_arrays"


# --- the featurizer --------------------------------------------------------------------

FEAT = FeaturizerConfig(points_per_period=16, thin=2, capacity=1 << 16)
CHUNK = 500  # samples a chunk; 100 a period at 1 MS/s and 10 kHz


def good_chunk(k: int, **over) -> bytes:
    """Chunk k of a clean stream: seq k, contiguous samples, a 10 kHz sine at 1 MS/s."""
    values = dict(
        instrument="sim0",
        run_id="r1",
        seq=k,
        t_ns=k,
        first_sample=k * CHUNK,
        n_samples=CHUNK,
        sample_rate_hz=1e6,
        adc_bits=14,
        volts_per_lsb=1 / 8192,
        nm_per_volt=20.0,
        drive_frequency_hz=1e4,
        drive_phase_rad=(2 * np.pi * k * CHUNK / 100) % (2 * np.pi),
        drive_amplitude_nm=0.1,
        sweep_step=0,
    )
    samples = over.pop("samples", None)
    values.update(over)
    n = values["n_samples"]
    i = values["first_sample"] + np.arange(n)
    if samples is None:
        samples = np.round(3000 * np.cos(2 * np.pi * i / 100)).astype(np.int16)
    return bytes(m.encode(m.RawChunk.make(**values), {"samples": samples}))


#: chunks that decode but that the node must refuse, made against the next good chunk k
SEMANTIC_CHUNKS = {
    "out_of_order": lambda k: good_chunk(k - 1),
    "implausible": lambda k: good_chunk(k, seq=2**62, first_sample=2**62),
    "overlap": lambda k: good_chunk(k, first_sample=k * CHUNK - 1),
    "sample_rate_change": lambda k: good_chunk(k, sample_rate_hz=2e6),
    "calibration_change": lambda k: good_chunk(k, nm_per_volt=21.0),
    "too_large": lambda k: good_chunk(k, n_samples=1 << 16, samples=np.zeros(1 << 16, np.int16)),
    "out_of_range": lambda k: good_chunk(k, adc_bits=4),
    "bad_frequency": lambda k: good_chunk(k, drive_frequency_hz=1e300),
}
raw_garbage = (garbage | valid()).filter(lambda p: rejection(p, m.RawChunk) is not None)


def _outputs_equal(a, b) -> None:
    assert [(n, msg) for n, msg, _ in a] == [(n, msg) for n, msg, _ in b]
    for (_, _, x), (_, _, y) in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])


@fuzz(50)
@given(
    st.lists(
        st.just("good") | st.sampled_from(sorted(SEMANTIC_CHUNKS)) | raw_garbage,
        min_size=1,
        max_size=14,
    )
)
def test_featurizer_counts_each_bad_payload_once_and_good_chunks_pass(events) -> None:
    """Bad payloads between the chunks of a clean stream are each counted once under
    their reason and change nothing: the good chunks give exactly the outputs they give
    alone."""
    node, clean = FeaturizerNode(FEAT, producer="p"), FeaturizerNode(FEAT, producer="p")
    seen: list[str] = []
    node.on_reject = lambda reason, detail: seen.append(reason)
    out, alone = [], []
    k = 0
    for event in ["good", *events]:
        before = node.counters.copy()
        if event == "good":
            payload = good_chunk(k)
            got = node.process_payload(payload, 0)
            alone += clean.process_payload(payload, 0)
            out += got
            k += 1
            assert node.counters["chunks_ok"] == before["chunks_ok"] + 1
            assert node.counters["rejected"] == before["rejected"]
            continue
        if isinstance(event, str):
            payload, reason = SEMANTIC_CHUNKS[event](k), event
        else:
            payload, reason = event, rejection(event, m.RawChunk)
        assert node.process_payload(payload, 0) == []
        assert node.counters["rejected"] == before["rejected"] + 1
        assert node.counters[f"rejected_{reason}"] == before[f"rejected_{reason}"] + 1
        assert node.counters["chunks_ok"] == before["chunks_ok"]
        assert seen[-1] == reason
    c = node.counters
    assert c["chunks_in"] == c["chunks_ok"] + c["rejected"] == len(events) + 1
    assert c["rejected"] == len(seen) and c["gaps"] == 0
    _outputs_equal(out, alone)
    if k >= 3:
        assert c["periods_out"] > 0


finite_positive = st.floats(min_value=5e-324, max_value=1.7e308)


@st.composite
def wild_chunks(draw):
    """Chunks valid to the codec with any header values its schema allows."""
    n = draw(st.integers(1, 1500))
    seed = draw(st.integers(0, 2**32 - 1))
    bits = draw(st.integers(2, 16))
    amp = draw(st.sampled_from([0, 1, 2 ** (bits - 2), 2 ** (bits - 1), 32767]))
    samples = np.random.default_rng(seed).integers(-amp, amp + 1, n).astype(np.int16)
    msg = m.RawChunk.make(
        instrument="sim0",
        run_id=draw(st.sampled_from(["r1", "r2"])),
        seq=draw(st.integers(0, 5) | st.integers(0, 2**63 - 1)),
        t_ns=draw(st.integers(0, 2**63 - 1)),
        first_sample=draw(st.integers(0, 5000) | st.integers(0, 2**80)),
        n_samples=n,
        sample_rate_hz=draw(finite_positive | st.just(1e6)),
        adc_bits=bits,
        volts_per_lsb=draw(finite_positive | st.just(1 / 8192)),
        nm_per_volt=draw(finite_positive | st.just(20.0)),
        drive_frequency_hz=draw(finite_positive | st.sampled_from([1e4, 5e5, 1e6])),
        drive_phase_rad=draw(st.none() | st.floats(-1e300, 1e300) | st.just(0.0)),
        drive_amplitude_nm=draw(st.floats(0, 1e300)),
        sweep_step=draw(st.integers(-(2**70), 2**70)),
    )
    return bytes(m.encode(msg, {"samples": samples}))


@fuzz(60)
@given(st.lists(wild_chunks(), min_size=1, max_size=4))
def test_featurizer_survives_any_header_the_schema_allows(chunks) -> None:
    """Valid chunks with extreme rates, frequencies, phases, calibrations and indices
    are processed or rejected, never raised; chunks_in = chunks_ok + rejected, and every
    output is a message the codec takes back. And the node still serves: a clean stream
    of the same run after them is taken up within RESYNC_AFTER chunks, and measured."""
    from afm_core.streams import RESYNC_AFTER

    node = FeaturizerNode(FEAT)
    for payload in chunks:
        for name, msg, arrays in node.process_payload(payload, 7):
            assert name in (keys.PERIODS, keys.WINDOWS)
            _round_trips(m.decode(m.encode(msg, arrays)))
    c = node.counters
    assert c["chunks_in"] == c["chunks_ok"] + c["rejected"] == len(chunks)
    ok = c["chunks_ok"]
    periods = 0
    for k in range(RESYNC_AFTER + 6):
        out = node.process_payload(good_chunk(k), 8)
        periods += sum(msg.n_periods for name, msg, _ in out if name == keys.PERIODS)
    assert c["chunks_ok"] - ok >= 6 and periods > 0, c


class _Pub:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, payload) -> None:
        self.sent.append(bytes(payload))


class _Stop:
    """``stopped`` once ``done()`` says so."""

    def __init__(self, done) -> None:
        self.done = done

    @property
    def stopped(self) -> bool:
        return self.done()


class _Inbox:
    via_shm = 0

    def __init__(self, payloads: list[bytes]) -> None:
        self.items = list(payloads)

    def get(self, timeout: float):
        return ("afm/sim0/raw", self.items.pop(0)) if self.items else None


class _Session:
    """What a service's loop asks of its session, without a network: publishers that
    keep what is put, an inbox and subscriptions fed from ``payloads``."""

    def __init__(self, payloads: list[bytes]) -> None:
        self.payloads = payloads
        self.pubs: dict[str, _Pub] = {}
        self.inboxes: list[_Inbox] = []
        self.queryables: dict = {}

    def publisher(self, key: str, reliable: bool = True, block: bool = True) -> _Pub:
        return self.pubs.setdefault(key, _Pub())

    def inbox(self, key: str, maxsize: int = 32) -> _Inbox:
        self.inboxes.append(_Inbox(self.payloads))
        return self.inboxes[-1]

    def subscribe(self, key: str, callback) -> None:
        for p in self.payloads:
            callback(key, p)

    def queryable(self, key: str, handler) -> None:
        self.queryables[key] = handler


@fuzz(25)
@given(st.lists(st.just("good") | raw_garbage, min_size=1, max_size=10))
def test_featurizer_service_loop_publishes_only_whole_frames(events) -> None:
    """The featurizer's service loop (services._node.serve, fifo intake) takes garbage
    between good chunks without ending; it publishes exactly the node's outputs, each a
    frame the codec takes back."""
    from services._node import serve

    payloads, k = [], 0
    for e in ["good", *events]:
        payloads.append(good_chunk(k) if e == "good" else e)
        k += e == "good"
    session = _Session(payloads)
    node = FeaturizerNode(FEAT)
    stop = _Stop(lambda: bool(session.inboxes) and not session.inboxes[0].items)
    assert serve(node, session, "sim0", stop, intake="fifo") == 0
    assert node.counters["chunks_in"] == len(payloads)
    assert node.counters["rejected"] == len(payloads) - k and node.counters["chunks_ok"] == k
    sent = {
        name: session.pubs[keys.key("sim0", name)].sent for name in (keys.PERIODS, keys.WINDOWS)
    }
    for name, expect in ((keys.PERIODS, m.PeriodScalars), (keys.WINDOWS, m.PeriodWindows)):
        for p in sent[name]:
            _round_trips(m.decode(p, expect=expect))
    assert (
        sum(m.decode(p).msg.n_periods for p in sent[keys.PERIODS]) == node.counters["periods_out"]
    )


# --- inference -------------------------------------------------------------------------

POINTS = 300
F_HZ, FS = 170e3, 250e6


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """The 2 x 16 test model, with torch on one thread as the inference service runs it
    (--threads 1; two threads on a loaded 2-core machine are ten times slower)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    path = tmp_path_factory.mktemp("fuzz_model") / "model.ts"
    build_tiny_model(path)
    yield str(path)
    torch.set_num_threads(threads)


def _cosines(w: int) -> np.ndarray:
    theta = 2 * np.pi * np.arange(POINTS) / POINTS
    u = 10 * np.cos(theta)
    du = -2 * np.pi * F_HZ * 10 * np.sin(theta)
    return np.broadcast_to(np.stack([u, du]), (w, 2, POINTS)).astype(np.float32)


def windows_payload(
    seq: int, index, windows=None, points: int = POINTS, freq=F_HZ, t_ns: int = 1000, start=None
) -> bytes:
    """``test_inference.windows_payload`` with cosine windows by default."""
    windows = _cosines(len(index))[:, :, :points] if windows is None else windows
    return inference_windows_payload(
        seq,
        index,
        run_id="r1",
        t_ns=t_ns,
        points=points,
        start_sample=start,
        windows=windows,
        freq=freq,
    )


def good_windows(k: int) -> bytes:
    return windows_payload(k, [20 * k, 20 * k + 10])


def _nan_windows(k: int) -> bytes:
    w = _cosines(2).copy()
    w[1, 1, 7] = np.inf
    return windows_payload(k, [20 * k, 20 * k + 10], windows=w)


SEMANTIC_WINDOWS = {
    "nan": _nan_windows,
    "bad_frequency": lambda k: windows_payload(k, [20 * k, 20 * k + 10], freq=[F_HZ, 0.0]),
    "model_mismatch": lambda k: windows_payload(k, [20 * k], points=200),
    "out_of_order": lambda k: windows_payload(k, [20 * k - 30]),
    "implausible": lambda k: windows_payload(k, [20 * k + 2**61]),
}
windows_garbage = (garbage | valid(largest=2)).filter(
    lambda p: rejection(p, m.PeriodWindows) is not None
)


def _modes_of(outputs) -> list[m.Modes]:
    return [msg for name, msg, _ in outputs if name == keys.MODES]


@fuzz(12)
@given(
    st.lists(
        st.just("good") | st.sampled_from(sorted(SEMANTIC_WINDOWS)) | windows_garbage,
        min_size=1,
        max_size=10,
    )
)
def test_inference_counts_each_bad_payload_once_and_good_windows_pass(tiny_model, events) -> None:
    """Bad windows payloads (the codec's, NaN, a frequency <= 0, another window length,
    periods going back) are each counted once under their reason; every good window is
    analysed, in order, with the flags it gets without them."""
    config = InferenceConfig(model_path=tiny_model, batch=4, queue=1000, forecast_every=2)
    node, clean = InferenceNode(config), InferenceNode(config)
    seen: list[str] = []
    node.on_reject = lambda reason, detail: seen.append(reason)
    out, alone, k = [], [], 0
    for event in ["good", *events]:
        before = node.counters.copy()
        if event == "good":
            payload = good_windows(k)
            out += node.process_payload(payload, 5)
            alone += clean.process_payload(payload, 5)
            k += 1
            assert node.counters["windows_in"] == before["windows_in"] + 2
            assert node.counters["rejected"] == before["rejected"]
            continue
        if isinstance(event, str):
            payload, reason = SEMANTIC_WINDOWS[event](k), event
        else:
            payload, reason = event, rejection(event, m.PeriodWindows)
        assert node.process_payload(payload, 5) == []
        assert node.counters["rejected"] == before["rejected"] + 1
        assert node.counters[f"rejected_{reason}"] == before[f"rejected_{reason}"] + 1
        assert node.counters["windows_in"] == before["windows_in"]
        assert seen[-1] == reason
    while node.queue:
        out += node.step(6)
    while clean.queue:
        alone += clean.step(6)
    c = node.counters
    assert c["messages_in"] == len(events) + 1 and c["rejected"] == len(seen)
    assert c["windows_analysed"] == c["windows_in"] == 2 * k and c["dropped"] == 0
    modes, ref = _modes_of(out), _modes_of(alone)
    want = [i for j in range(k) for i in (20 * j, 20 * j + 10)]
    assert [i for msg in modes for i in msg.period_index] == want
    assert [msg.period_index for msg in modes] == [msg.period_index for msg in ref]
    for a, b in zip(modes, ref, strict=True):
        for mode in ("mode2", "mode3"):
            pa, pb = getattr(a, mode).probability, getattr(b, mode).probability
            assert pa.keys() == pb.keys()
            for s in pa:
                np.testing.assert_allclose(pa[s], pb[s], rtol=1e-5, atol=1e-7)


@st.composite
def extreme_windows(draw, k: int):
    """A windows payload valid to the codec, finite, with values from subnormal to
    float32's largest, and headers at their extremes."""
    w = draw(st.integers(1, 3))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    scale = 10.0 ** draw(st.integers(-45, 38))
    x = rng.standard_normal((w, 2, POINTS)) * scale
    x = np.clip(x, -3.4e38, 3.4e38).astype(np.float32)
    for _ in range(draw(st.integers(0, 3))):
        x.flat[draw(st.integers(0, x.size - 1))] = draw(
            st.sampled_from([3.4028235e38, -3.4028235e38, 1e-45, 0.0, -0.0])
        )
    base = draw(st.integers(0, 2**40)) + k * 2**41
    index = base + np.cumsum(draw(st.lists(st.integers(1, 2**20), min_size=w, max_size=w)))
    return windows_payload(
        draw(st.integers(0, 2**63 - 1)),
        index,
        windows=x,
        freq=draw(st.lists(finite_positive, min_size=w, max_size=w)),
        t_ns=draw(st.integers(0, 2**63 - 1)),
        start=np.array(draw(st.lists(st.floats(-1e308, 1e308), min_size=w, max_size=w))),
    )


@fuzz(15)
@given(st.data())
def test_inference_survives_extreme_finite_windows(tiny_model, data) -> None:
    """Windows that are finite but huge or tiny, with frequencies, times and indices at
    their extremes, are analysed without an exception, and every Modes, Forecast and
    Alert emitted (forecast errors included) is a message the codec takes back."""
    node = InferenceNode(
        InferenceConfig(model_path=tiny_model, batch=2, queue=64, forecast_every=1)
    )
    n = data.draw(st.integers(1, 3))
    out = []
    for k in range(n):
        out += node.process_payload(data.draw(extreme_windows(k)), 2**62)
    while node.queue:
        out += node.step(2**62)
    c = node.counters
    # jumps of 2**41 periods in no time are not believed (the stream's position is
    # never taken from one message); every window that was taken is analysed
    assert c["rejected"] == c["rejected_implausible"] + c["rejected_out_of_order"]
    assert c["windows_analysed"] == c["windows_in"] > 0
    for _name, msg, arrays in out:
        _round_trips(m.decode(m.encode(msg, arrays or None)))
    node.gauges()


def test_forecast_errors_of_huge_windows_are_numbers(tiny_model) -> None:
    """Windows of 1e30 nm (finite float32) after ordinary ones: the forecast error is a
    finite number, not the inf of float32 squares that made Modes invalid and ended
    the service."""
    node = InferenceNode(
        InferenceConfig(model_path=tiny_model, batch=2, queue=64, forecast_every=1)
    )
    out = node.process_payload(good_windows(0), 5)
    huge = windows_payload(1, [20, 30], windows=_cosines(2) / 10 * np.float32(1e30))
    out += node.process_payload(huge, 6)
    (_, second, _) = [o for o in out if o[0] == keys.MODES][1]
    assert all(e is not None and np.isfinite(e) for e in second.forecast_nrmse)
    _round_trips(m.decode(m.encode(second)))


@fuzz(8)
@given(st.lists(st.just("good") | windows_garbage, min_size=1, max_size=8))
def test_inference_service_loop_takes_garbage_and_goes_on(tiny_model, events) -> None:
    """The inference service loop (services._node.serve, queue intake) ingests garbage
    between good windows, analyses every good window and publishes only messages the
    codec takes back."""
    from services._node import serve

    payloads, k = [], 0
    for e in ["good", *events]:
        payloads.append(good_windows(k) if e == "good" else e)
        k += e == "good"
    node = InferenceNode(InferenceConfig(model_path=tiny_model, batch=4, batch_ms=0.0))
    session = _Session(payloads)
    stop = _Stop(lambda: node.counters["messages_in"] == len(payloads) and not node.queue)
    assert serve(node, session, "sim0", stop, intake="queue", depth=65536) == 0
    c = node.counters
    assert c["rejected"] == len(payloads) - k and c["windows_analysed"] == 2 * k
    modes = [m.decode(p, expect=m.Modes).msg for p in session.pubs["afm/sim0/modes"].sent]
    assert sum(msg.n_windows for msg in modes) == 2 * k
    for key in ("afm/sim0/pred", "afm/sim0/alerts"):
        for p in session.pubs[key].sent:
            _round_trips(m.decode(p))


# --- the control queryable -------------------------------------------------------------


@pytest.fixture(scope="module")
def fpga_parts():
    """fpga_sim settings with a two-step sweep at 64 points an orbit, and its table."""
    from afm_core.sim.fpga import AdcConfig
    from services.fpga_sim import FpgaSimSettings, compute_table

    plan = m.SweepPlan(
        start_hz=166e3, stop_hz=166.2e3, step_hz=166, dwell_s=1e-5, direction="forward"
    )
    s = FpgaSimSettings(
        adc=AdcConfig(orbit_points=64, chunk_samples=1024), sweep=plan, autostart=False
    )
    return s, compute_table(s, quiet=True)


class _Inline(queue.Queue):
    """The service loop's command queue, run at once: ``serve`` does exactly this with
    each command it takes; a sweep's orbits are waited for, as the loop's next turns
    would (``poll_job``)."""

    def __init__(self, sim) -> None:
        super().__init__()
        self.sim = sim

    def put(self, item, block=True, timeout=None) -> None:
        if item.take():
            item.answer(self.sim._handle(item.req))
        if self.sim.job is not None:
            self.sim.job._thread.join(60)
            self.sim.poll_job()


def _sim(fpga_parts):
    from services.fpga_sim import FpgaSim, Pacer

    s, table = fpga_parts
    sim = FpgaSim(s, _Session([]), Pacer("max"), table)
    sim._commands = _Inline(sim)
    return sim


def _sweeps(plan: m.SweepPlan):
    """Sweeps refused before any orbit is computed, and the cheap one in force."""
    f = st.floats(min_value=5e-324, max_value=1.7e308)
    cheap = plan.model_dump()
    return (
        st.builds(lambda a: {"start_hz": a, "stop_hz": a, "step_hz": 1.0}, f)  # stop <= start
        | st.just({"start_hz": 1.0, "stop_hz": 1e300, "step_hz": 1e-300})  # inf steps
        | st.builds(
            lambda key, v: {**cheap, key: v},
            st.sampled_from(["dwell_s", "direction", "repeats"]),
            json_values | st.sampled_from([1e-9, 1e300, 1.7e308, "backward"]),
        )
        | json_values
    )


@st.composite
def control_payloads(draw, plan):
    """Bytes, any JSON, or a request with a known or unknown command, maybe a sweep and
    maybe a key no request has."""
    kind = draw(st.integers(0, 3))
    if kind == 0:
        return draw(st.binary(max_size=40) | st.sampled_from(CRAFTED))
    if kind == 1:
        return json.dumps(draw(json_values)).encode()
    req: dict = {
        "command": draw(
            st.sampled_from(["start", "stop", "state", "set_sweep", "START", "", "reboot"])
            | json_values
        )
    }
    if kind == 3:
        req["sweep"] = draw(_sweeps(plan))
    if draw(st.booleans()):
        req[draw(st.text(max_size=6))] = draw(json_values)
    return json.dumps(req).encode()


@fuzz(40)
@given(st.data())
def test_control_queryable_answers_every_payload(fpga_parts, data) -> None:
    """Every control payload gets a ControlReply: bad JSON or an unknown command is
    refused and counted once in control_rejected, a valid command is carried out or
    refused with a reason, and the service keeps its state straight."""
    from services.fpga_sim import FpgaSim

    sim: FpgaSim = _sim(fpga_parts)
    handler = sim.session.queryables[keys.key("sim0", keys.CONTROL)]
    for payload in data.draw(st.lists(control_payloads(fpga_parts[0].sweep), max_size=6)):
        before, state = sim.counters.copy(), sim.state
        reply = m.ControlReply.model_validate_json(handler(payload))
        try:
            req = m.ControlRequest.model_validate_json(payload)
        except ValueError:
            assert not reply.ok and reply.error.startswith("bad request")
            assert sim.counters["control_rejected"] == before["control_rejected"] + 1
            assert sim.state == state
            continue
        assert sim.counters[f"control_{req.command}"] == before[f"control_{req.command}"] + 1
        assert sim.counters["control_rejected"] == before["control_rejected"]
        assert reply.state == sim.state in ("idle", "running")
        if req.command == "state":
            assert reply.ok
        elif req.command == "start":
            assert reply.ok == (state == "idle") and sim.state == "running"
        elif req.command == "stop":
            assert reply.ok == (state == "running") and sim.state == "idle"
        elif state == "running" or req.sweep is None:
            assert not reply.ok
        if sim.state == "running":
            sim.tick()  # what the loop does next: a chunk of the sweep in force


def test_a_command_its_caller_gave_up_on_is_never_carried_out(fpga_parts) -> None:
    """The loop did not take a start within ANSWER_S (it was busy): the caller is told
    it was not carried out, and the loop, coming to it later, drops it."""
    from services.fpga_sim import FpgaSim, Pacer

    s, table = fpga_parts
    sim = FpgaSim(s, _Session([]), Pacer("max"), table)
    sim.ANSWER_S = 0.05
    handler = sim.session.queryables[keys.key("sim0", keys.CONTROL)]
    reply = m.ControlReply.model_validate_json(handler(b'{"command": "start"}'))
    assert not reply.ok and reply.error.startswith("not carried out"), reply
    cmd = sim._commands.get_nowait()  # what the loop finds next
    assert not cmd.take() and sim.state == "idle"
    assert sim.counters["control_unanswered"] == 1


def test_a_sweep_the_simulator_cannot_play_is_refused_not_started(fpga_parts) -> None:
    """set_sweep with orbits the simulator cannot find (NaN at 1e300 Hz), a dwell that
    overflows the chunk count, or 1e300 steps is refused with an error reply; each once
    crashed the service loop (at the next tick, at start, in set_sweep)."""
    sim = _sim(fpga_parts)
    handler = sim.session.queryables[keys.key("sim0", keys.CONTROL)]
    plan = fpga_parts[0].sweep.model_dump()
    for sweep in (
        {"start_hz": 1e300, "stop_hz": 1.5e300, "step_hz": 1e300, "direction": "forward"},
        {**plan, "dwell_s": 1e300},
        {"start_hz": 1.0, "stop_hz": 1e300, "step_hz": 1e-300},
    ):
        payload = json.dumps({"command": "set_sweep", "sweep": sweep}).encode()
        reply = m.ControlReply.model_validate_json(handler(payload))
        assert not reply.ok and reply.error.startswith("sweep refused"), reply
        assert reply.sweep.model_dump() == plan
    reply = m.ControlReply.model_validate_json(handler(b'{"command": "start"}'))
    assert reply.ok
    sim.tick()
    assert sim.counters["raw_published"] == 1


# --- the alert client and the status line ----------------------------------------------


def _bare_client(maxsize: int, callback=None) -> AlertClient:
    """An AlertClient without a session: only what its subscriber callback uses."""
    client = object.__new__(AlertClient)
    client.callback = callback
    client._q = queue.Queue(maxsize)
    client.received = client.rejected = client.dropped = 0
    return client


@fuzz(80)
@given(st.lists(any_payload, max_size=12), st.integers(1, 4), st.booleans())
def test_alert_client_counts_every_rejection_and_keeps_the_rest(payloads, maxsize, cb) -> None:
    """AlertClient._on never raises: anything but an Alert or Modes is counted in
    rejected, the rest reach the callback or the queue in order (the oldest dropped and
    counted when it is full)."""
    got: list[m.Message] = []
    client = _bare_client(maxsize, got.append if cb else None)
    wanted = []
    for p in payloads:
        client._on("afm/sim0/alerts", p)
        if rejection(p) is None and isinstance(m.decode(p).msg, m.Alert | m.Modes):
            wanted.append(m.decode(p).msg)
    assert client.received == len(wanted)
    assert client.rejected == len(payloads) - len(wanted)
    if not cb:
        while (msg := client.get(timeout=0)) is not None:
            got.append(msg)
        assert client.dropped == max(0, len(wanted) - maxsize)
        wanted = wanted[len(wanted) - len(got) :]
    assert got == wanted


@fuzz(60)
@given(st.lists(any_payload | valid([_status]), max_size=8))
def test_status_line_keeps_only_statuses(payloads) -> None:
    """up's StatusLine.on_status takes any payload without raising, keeps the latest
    Status of each service and can always print its line."""
    from services.up import StatusLine

    line = StatusLine()
    for p in payloads:
        line.on_status("afm/sim0/status/x", p)
    statuses = [m.decode(p).msg for p in payloads if rejection(p, m.Status) is None]
    assert line.latest == {s.service: s for s in statuses}
    assert isinstance(line.line([]), str)


# --- the recorder and the MCAP readers -------------------------------------------------

TOPICS = ["afm/sim0/raw", "afm/sim0/status/x", "afm/sim0/windows", "afm/sim0/run/start"]


@fuzz(25)
@given(st.lists(st.tuples(st.sampled_from(TOPICS), any_payload), min_size=1, max_size=10))
@example([(TOPICS[i % 4], p) for i, p in enumerate(CRAFTED)])
def test_recorder_records_every_payload_byte_identical(items) -> None:
    """Recorder.handle never raises on any payload: each one is written once, bytes as
    received, on a channel of its type (or a schema-less one, counted as unparsed)."""
    from services.recorder import Recorder, RecorderSettings

    with tempfile.TemporaryDirectory() as out:
        rec = Recorder(RecorderSettings(out=out), "sim0", {"software_version": "1"})
        for i, (topic, payload) in enumerate(items):
            rec.handle(topic, payload, 1_000 + i)
        rec.drain_and_close()
        c = rec.counts()
        records = [r for path in rec.recording.paths for r in mcap_io.read_messages(path)]
    # a binary frame whose checksum fails is not a message: counted, never written
    corrupt = [p[:4] == m.MAGIC and not m.intact(p) for _, p in items]
    # and a run's RunStart is recorded once (live, or learnt from the state on joining)
    started, dup = set(), [False] * len(items)
    for i, (_, p) in enumerate(items):
        info = None if corrupt[i] else mcap_io.peek(p)
        if info is not None and info.schema == "afm.RunStart":
            dup[i] = info.run_id in started
            started.add(info.run_id)
    assert c.get("run_start_duplicates", 0) == sum(dup)
    kept = [(i, t, p) for i, (t, p) in enumerate(items) if not corrupt[i] and not dup[i]]
    peeks = [mcap_io.peek(p) for _, _, p in kept]
    assert c["corrupt"] == sum(corrupt)
    assert c["written"] == len(kept) and c["raw_skipped"] == 0 and c["pending"] == 0
    assert c["unparsed"] == sum(p is None for p in peeks)
    assert [(r.topic, r.data, r.log_time) for r in records] == [
        (t, p, 1_000 + i) for i, t, p in kept
    ]
    for r, info in zip(records, peeks, strict=True):
        assert r.schema == (info.schema if info else "")
        if info:
            assert (r.publish_time, r.sequence) == (info.t_ns, info.seq & 0xFFFFFFFF)


@pytest.fixture(scope="module")
def mcap_files(tmp_path_factory) -> tuple[Path, list[bytes], list[tuple]]:
    """Finished recordings (raw chunks uncompressed, lz4, zstd; status in zstd), and
    what each holds."""
    from tests.unit.test_mcap_io import raw_payload, status_payload

    d = tmp_path_factory.mktemp("fuzz_mcap")
    sent = []
    for i in range(8):
        sent.append(("afm/sim0/raw", raw_payload(i, 256), 10_000 + 3 * i))
        sent.append(("afm/sim0/status/x", status_payload(i), 10_001 + 3 * i))
    sent.append(("afm/sim0/raw", b"not a message", 10_100))
    files = []
    for comp in ("none", "lz4", "zstd"):
        path = d / f"{comp}.mcap"
        policies = {
            "raw": mcap_io.ChunkPolicy(comp, 1500),
            "other": mcap_io.ChunkPolicy("zstd", 600),
        }
        f = mcap_io.McapFile(path, policies, fsync_on_close=False)
        for topic, payload, t in sent:
            f.write(topic, payload, t)
        f.close()
        files.append(path.read_bytes())
    return d, files, [(t, p, lt) for t, p, lt in sent]


@fuzz(60)
@given(st.data())
def test_a_corrupt_mcap_file_raises_mcap_error_or_is_salvaged(mcap_files, data) -> None:
    """A truncated, bit-flipped or random file: read_messages and topics_of finish or
    raise McapError (truncated: always McapError), summarize and recover never raise,
    recover writes a readable file, and from a truncated file it salvages only records
    the original holds, bytes unchanged; none of it takes long."""
    d, files, sent = mcap_files
    good = data.draw(st.sampled_from(files))
    kind = data.draw(st.sampled_from(["truncate", "flip", "random"]))
    if kind == "truncate":
        blob = good[: data.draw(st.integers(0, len(good) - 1))]
    elif kind == "flip":
        b = bytearray(good)
        for _ in range(data.draw(st.integers(1, 6))):
            b[data.draw(st.integers(0, len(b) - 1))] ^= data.draw(st.integers(1, 255))
        blob = bytes(b)
    else:
        blob = data.draw(st.binary(max_size=300))
    src, dst = d / "corrupt.mcap", d / "recovered.mcap"
    src.write_bytes(blob)
    t0 = time.monotonic()
    for read in (lambda: list(mcap_io.read_messages(src)), lambda: mcap_io.topics_of(src)):
        try:
            read()
            assert kind != "truncate", "a file without its footer was read as finished"
        except mcap_io.McapError:
            pass
    summary = mcap_io.summarize(src)
    report = mcap_io.recover(src, dst)
    back = list(mcap_io.read_messages(dst))
    assert report.messages == len(back) == summary["messages"] <= len(sent)
    if kind == "truncate":
        original = {(t, p, lt) for t, p, lt in sent}
        assert all((r.topic, r.data, r.log_time) in original for r in back)
        assert not summary["complete"] or summary["messages"] == len(sent)
    assert time.monotonic() - t0 < 10


def test_a_message_on_a_channel_never_declared_ends_the_scan_there(tmp_path) -> None:
    """A message whose channel has no record (a corrupt channel id): read_messages raises
    McapError, summarize and recover keep what came before it and say where they
    stopped (both raised KeyError)."""
    from tests.unit.test_mcap_io import status_payload

    path = tmp_path / "orphan.mcap"
    f = mcap_io.McapFile(path, fsync_on_close=False)
    f.write("afm/sim0/status/x", status_payload(0), 10)
    f.flush()  # the good message in a chunk of its own
    f._kind_of_channel[7] = "other"
    f.add_message(7, 11, 11, 1, b"orphan")
    f.write("afm/sim0/status/x", status_payload(2), 12)
    f.close()
    with pytest.raises(mcap_io.McapError):
        list(mcap_io.read_messages(path))
    summary = mcap_io.summarize(path)
    assert summary["messages"] == 1 and "channel 7" in summary["stopped"]
    report = mcap_io.recover(path, tmp_path / "back.mcap")
    assert report.messages == 1 and "channel 7" in report.stopped
    (back,) = mcap_io.read_messages(tmp_path / "back.mcap")
    assert back.data == status_payload(0)
