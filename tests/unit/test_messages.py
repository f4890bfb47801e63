"""Messages: the models are the truth; frames decode with frombuffer; bad input says why."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from afm_core import keys
from afm_core import messages as m


def raw_chunk(n: int = 1000, **over) -> tuple[m.RawChunk, dict[str, np.ndarray]]:
    values = dict(
        instrument="sim0",
        run_id="r1",
        seq=3,
        t_ns=1,
        first_sample=3000,
        n_samples=n,
        sample_rate_hz=250e6,
        adc_bits=14,
        volts_per_lsb=1 / 8192,
        nm_per_volt=20.0,
        drive_frequency_hz=166e3,
        drive_phase_rad=0.5,
        drive_amplitude_nm=0.063,
        sweep_step=0,
    )
    values.update(over)
    samples = (np.arange(n) % 2000 - 1000).astype(np.int16)
    return m.RawChunk.make(**values), {"samples": samples}


def test_binary_round_trip_is_exact_and_zero_copy() -> None:
    msg, arrays = raw_chunk()
    payload = m.encode(msg, arrays)
    assert bytes(payload[:4]) == m.MAGIC
    d = m.decode(payload)
    assert d.msg.model_copy(update={"arrays": []}) == msg
    np.testing.assert_array_equal(d.arrays["samples"], arrays["samples"])
    assert d.arrays["samples"].dtype == np.dtype("<i2")
    assert d.arrays["samples"].base is not None  # a view on the payload, not a copy
    (hlen,) = struct.unpack_from("<I", payload, 4)
    spec = d.msg.arrays[0]
    assert (-(-(8 + hlen) // 8) * 8 + spec.offset) % 8 == 0  # 8-byte aligned data


def test_multi_array_frame_round_trip() -> None:
    msg = m.PeriodWindows.make(
        instrument="sim0",
        run_id="r1",
        seq=0,
        t_ns=5,
        source_seq=2,
        n_windows=3,
        points_per_period=16,
        thin=100,
        derivative="test",
    )
    arrays = {
        "period_index": np.array([0, 100, 200]),
        "start_sample": np.array([1.5, 150600.25, 301200.0]),
        "drive_frequency_hz": np.full(3, 166e3),
        "windows": np.random.default_rng(0).standard_normal((3, 2, 16)).astype(np.float32),
    }
    d = m.decode(m.encode(msg, arrays))
    for name, a in arrays.items():
        np.testing.assert_array_equal(d.arrays[name], a)


def test_json_messages_are_plain_json() -> None:
    msg = m.Status.make(
        instrument="sim0",
        run_id="",
        seq=1,
        t_ns=2,
        service="x",
        state="running",
        uptime_s=1.0,
        counters={"a": 1},
    )
    payload = m.encode(msg)
    assert json.loads(payload)["schema_name"] == "afm.Status"
    assert m.decode(payload).msg == msg


def _corrupt_header(payload: bytes | bytearray, edit) -> bytes:
    (hlen,) = struct.unpack_from("<I", payload, 4)
    header = json.loads(bytes(payload[8 : 8 + hlen]))
    edit(header)
    new = json.dumps(header).encode()
    data_start = -(-(8 + hlen) // 8) * 8
    new_start = -(-(8 + len(new)) // 8) * 8
    return sealed(
        m.MAGIC
        + struct.pack("<I", len(new))
        + new
        + b"\0" * (new_start - 8 - len(new))
        + bytes(payload[data_start:-8])
    )


def sealed(body: bytes) -> bytes:
    """``body`` with its checksum trailer: a frame as a (careless or hostile) sender
    would seal it, so the reason found is the structural one, not ``corrupt``."""
    return bytes(m.seal(bytearray(body) + bytearray(8)))


def _good() -> bytes:
    return bytes(m.encode(*raw_chunk()))


MALFORMED = {
    "bad_magic": lambda: b"XXXX" + _good()[4:],
    "truncated": lambda: sealed(_good()[:-18]),
    "bad_json": lambda: sealed(m.MAGIC + struct.pack("<I", 5) + b"{nope" + b"\0" * 3),
    # bytes changed after sealing: one sample, a header digit, the trailer itself
    "corrupt": lambda: _flip(_good(), -100),
    "unknown_schema": lambda: _corrupt_header(_good(), lambda h: h.update(schema_name="afm.X")),
    "unknown_version": lambda: _corrupt_header(_good(), lambda h: h.update(schema_version=9)),
    "wrong_length": lambda: _corrupt_header(_good(), lambda h: h.update(n_samples=999)),
    "bad_header": lambda: _corrupt_header(_good(), lambda h: h.update(sample_rate_hz="NaN")),
    "bad_arrays": lambda: _corrupt_header(_good(), lambda h: h["arrays"][0].update(dtype="<f4")),
}


def _flip(payload: bytes, at: int) -> bytes:
    b = bytearray(payload)
    b[at] ^= 0x10
    return bytes(b)


@pytest.mark.parametrize("at", [8 + 20, -100, -1])
def test_a_changed_byte_anywhere_is_corrupt(at: int) -> None:
    """Header, samples or trailer: a frame is intact or refused, never read changed."""
    good = _good()
    assert m.intact(good)
    bad = _flip(good, at)
    assert not m.intact(bad)
    with pytest.raises(m.MessageError) as err:
        m.decode(bad)
    assert err.value.reason == "corrupt"


def test_frame_views_write_into_the_frame() -> None:
    """A producer fills the arrays in place; sealing then makes the frame decode."""
    msg, arrays = raw_chunk()
    buf, views = m.frame(msg, {k: v.shape for k, v in arrays.items()})
    views["samples"][...] = arrays["samples"]
    assert not m.intact(buf)
    d = m.decode(m.seal(buf))
    np.testing.assert_array_equal(d.arrays["samples"], arrays["samples"])
    assert bytes(buf) == bytes(m.encode(msg, arrays))


@pytest.mark.parametrize("reason", sorted(MALFORMED))
def test_malformed_frames_are_rejected_with_a_reason(reason: str) -> None:
    with pytest.raises(m.MessageError) as err:
        m.decode(MALFORMED[reason]())
    assert err.value.reason == reason


def test_nan_in_a_header_is_rejected() -> None:
    payload = _corrupt_header(_good(), lambda h: h.update(drive_frequency_hz=float("nan")))
    with pytest.raises(m.MessageError, match="bad_"):
        m.decode(payload)


def test_expecting_a_type() -> None:
    status = m.encode(
        m.RunStop.make(
            instrument="a", run_id="r", seq=0, t_ns=0, status="completed", chunks=0, samples=0
        )
    )
    with pytest.raises(m.MessageError) as err:
        m.decode(status, expect=m.RawChunk)
    assert err.value.reason == "unexpected_type"


def test_committed_schemas_match_the_models() -> None:
    committed = {p.stem: json.loads(p.read_text()) for p in m.SCHEMA_DIR.glob("*.json")}
    current = m.json_schemas()
    assert set(committed) == set(current), "did you forget to regenerate? run: afm schemas"
    for name, schema in current.items():
        assert committed[name] == json.loads(json.dumps(schema)), (
            f"{name} drifted from its model: did you forget to regenerate? run: afm schemas"
        )


def test_keys() -> None:
    assert keys.key("sim0", keys.RAW) == "afm/sim0/raw"
    assert keys.everything("sim0") == "afm/sim0/**"
    assert keys.name_of("afm/sim0/status/featurizer") == ("sim0", "status/featurizer")
    for bad in ("", "a/b", "a*", "$x", "x" * 65):
        with pytest.raises(ValueError):
            keys.check_instrument(bad)
