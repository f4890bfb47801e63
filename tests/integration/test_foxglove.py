"""afm foxglove between the live pipeline (fpga_sim at 25 MS/s, featurizer, inference on an
untrained model) and a Foxglove WebSocket client: every channel is advertised, and each
carries what it says, while bad payloads are counted and the bridge goes on. The views it
shows (afm_core/foxglove_views.py) are checked first on messages made here, no network.

The client is a minimal RFC 6455 one speaking the Foxglove SDK's subprotocol
(foxglove.sdk.v1: JSON advertise / subscribe, binary message data of opcode 1), so the
test needs no WebSocket package.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import socket
import struct
import sys
import threading
import time

import numpy as np
import pytest

from afm_core import foxglove_views as views
from afm_core import keys, pipeline
from afm_core import messages as m
from afm_core.transport import Session, TransportConfig, free_endpoint
from services.bench import stream_commands
from tests.helpers import log_of, poll
from tests.integration.test_inference_chain import inference_cmd
from tests.integration.test_stream import start, stop
from tests.unit.test_inference import build_tiny_model

SWEEP_HZ = (165000.0, 167000.0, 500.0)
STREAM = [
    *("--pace", "realtime", "--sample-rate", "25e6", "--repeats", "0"),
    *("--start-hz", "165000", "--stop-hz", "167000", "--step-hz", "500", "--dwell", "0.02"),
]
CHUNK = 65536


class FoxgloveClient:
    """A Foxglove WebSocket client that subscribes to every channel advertised and keeps
    what comes: ``channels`` (topic -> advertisement), ``messages`` (topic -> [(log time,
    payload)])."""

    def __init__(self, port: int, timeout: float = 10.0) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                "Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n"
            ).encode()
        )
        self._buf = b""
        head = self._read_until(b"\r\n\r\n").decode()
        assert head.startswith("HTTP/1.1 101"), head
        assert "sec-websocket-protocol: foxglove.sdk.v1" in head.lower(), head
        self.lock = threading.Lock()
        self.server_info: dict | None = None
        self.channels: dict[str, dict] = {}
        self.messages: dict[str, list[tuple[int, bytes]]] = {}
        self._by_id: dict[int, str] = {}
        self._send_lock = threading.Lock()
        self.closed = threading.Event()
        self.sock.settimeout(0.5)
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _read_until(self, mark: bytes) -> bytes:
        while mark not in self._buf:
            self._fill()
        head, _, self._buf = self._buf.partition(mark)
        return head

    def _fill(self) -> None:
        data = self.sock.recv(1 << 16)
        if not data:
            raise ConnectionError("the server closed the connection")
        self._buf += data

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            self._fill()
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _frame(self) -> tuple[int, bytes]:
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._read(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._read(8))[0]
        mask = self._read(4) if b1 & 0x80 else None
        data = self._read(n)
        if mask:
            data = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
        return b0 & 0x0F, data

    def _send(self, opcode: int, data: bytes) -> None:
        mask = os.urandom(4)
        n = len(data)
        if n < 126:
            head = struct.pack(">BB", 0x80 | opcode, 0x80 | n)
        elif n < 1 << 16:
            head = struct.pack(">BBH", 0x80 | opcode, 0x80 | 126, n)
        else:
            head = struct.pack(">BBQ", 0x80 | opcode, 0x80 | 127, n)
        body = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
        with self._send_lock:
            self.sock.sendall(head + mask + body)

    def _loop(self) -> None:
        try:
            while not self.closed.is_set():
                try:
                    opcode, data = self._frame()
                except TimeoutError:
                    continue
                if opcode == 1:
                    self._on_json(json.loads(data))
                elif opcode == 2 and data[0] == 1:  # message data
                    sub, log_time = struct.unpack_from("<IQ", data, 1)
                    with self.lock:
                        self.messages.setdefault(self._by_id[sub], []).append((log_time, data[13:]))
                elif opcode == 9:
                    self._send(10, data)
                elif opcode == 8:
                    break
        except (ConnectionError, OSError):
            pass
        finally:
            self.closed.set()

    def _on_json(self, msg: dict) -> None:
        if msg["op"] == "serverInfo":
            self.server_info = msg
        elif msg["op"] == "advertise":
            with self.lock:
                for ch in msg["channels"]:
                    self.channels[ch["topic"]] = ch
                    self._by_id[ch["id"]] = ch["topic"]
            subs = [{"id": ch["id"], "channelId": ch["id"]} for ch in msg["channels"]]
            self._send(1, json.dumps({"op": "subscribe", "subscriptions": subs}).encode())

    def got(self, topic: str) -> list[tuple[int, bytes]]:
        with self.lock:
            return list(self.messages.get(topic, []))

    def close(self) -> None:
        if not self.closed.is_set():
            with contextlib.suppress(OSError):
                self._send(8, b"")
        self.closed.set()
        self._thread.join(timeout=2)
        self.sock.close()


class Statuses:
    """A test-side peer that keeps every service's latest status and sends control
    commands (it subscribes to nothing else: the machine has two cores to share)."""

    def __init__(self, endpoint: str) -> None:
        self.session = Session(TransportConfig(connect=[endpoint], listen=["tcp/127.0.0.1:0"]))
        self.lock = threading.Lock()
        self.latest: dict[str, m.Status] = {}
        self.session.subscribe(keys.status("sim0", "*"), self._on)

    def _on(self, key: str, payload: bytes) -> None:
        st = m.decode(payload, expect=m.Status).msg
        if key == keys.status("sim0", st.service):
            with self.lock:
                self.latest[st.service] = st

    def __getitem__(self, service: str) -> m.Status:
        with self.lock:
            return self.latest[service]

    def heard(self) -> set[str]:
        with self.lock:
            return set(self.latest)

    def control(self, **request) -> m.ControlReply:
        replies = self.session.query(keys.key("sim0", keys.CONTROL), json.dumps(request).encode())
        return m.ControlReply.model_validate_json(replies[0])

    def close(self) -> None:
        self.session.close()


def bridge_cmd(endpoint: str, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        pipeline.FOXGLOVE.module,
        "-e",
        endpoint,
        "--port",
        "0",  # any free port: the bridge's status says which (gauge "port")
        "--log-level",
        "WARNING",
        *extra,
    ]


def topic(name: str) -> str:
    return f"/afm/sim0/{name}"


STATIC = [
    topic("raw/envelope"),
    topic("periods/response"),
    topic("modes/flags"),
    topic("alerts"),
    topic("log"),
]
SERVICES = ("fpga_sim", "featurizer", "inference", "foxglove")


@pytest.mark.slow
def test_the_live_pipeline_in_foxglove(tmp_path) -> None:
    model = tmp_path / "model.ts"
    build_tiny_model(model)
    ep = free_endpoint()
    cmds = stream_commands(ep, STREAM, CHUNK)
    procs = {
        "fpga_sim": start(cmds["fpga_sim"]),
        "featurizer": start([*cmds["featurizer"], "--thin", "10"]),
        "inference": start(inference_cmd(ep, "--model", str(model), "--forecast-every", "0")),
        "foxglove": start(bridge_cmd(ep)),
    }
    statuses = Statuses(ep)
    client = None
    try:
        up = poll(lambda: set(SERVICES) <= statuses.heard(), 60)
        assert up, f"services not up in 60 s: heard {sorted(statuses.heard())}"

        def bridge() -> m.Status:
            return statuses["foxglove"]

        port = int(bridge().gauges["port"])
        client = FoxgloveClient(port)
        got = poll(lambda: set(STATIC) <= set(client.channels), 10)
        assert got, f"advertised {sorted(client.channels)}, not all of {STATIC}"
        info = client.server_info
        assert info is not None and info["name"] == "ModeWatch sim0", info
        schemas = {t: client.channels[t]["schemaName"] for t in STATIC}
        assert schemas == {
            topic("raw/envelope"): "afm.view.DeflectionEnvelope",
            topic("periods/response"): "afm.view.FrequencyResponse",
            topic("modes/flags"): "afm.view.ModeFlags",
            topic("alerts"): "afm.Alert",
            topic("log"): "foxglove.Log",
        }, schemas
        assert client.channels[topic("log")]["encoding"] == "protobuf"
        # the bridge has seen the subscriptions (its views are watched) before the run
        subscribed = poll(lambda: bridge().gauges.get("subscriptions", 0) >= len(STATIC), 10)
        assert subscribed, f"bridge gauges {bridge().gauges}"
        assert statuses.control(command="start").ok

        # one alert and a handful of bad payloads, as any peer on the network could send
        alert = m.Alert.make(
            instrument="sim0",
            run_id="forged-for-the-test",
            seq=0,
            t_ns=time.time_ns(),
            mode=2,
            transition="onset",
            cause="debounced",
            drive_frequency_hz=166000.0,
            period_index=10,
            confirmed_period_index=40,
            window_t_ns=time.time_ns(),
            probability=0.9,
            probabilities={"qrnn": 0.9},
            source="qrnn",
            debounce_windows=3,
            threshold_on={"qrnn": 0.5},
            threshold_off={"qrnn": 0.4},
            rule="test rule",
        )
        alert_payload = m.encode(alert)
        pubs = {
            n: statuses.session.publisher(keys.key("sim0", n))
            for n in (keys.RAW, keys.PERIODS, keys.MODES, keys.ALERTS)
        }
        assert poll(lambda: all(p.matched for p in pubs.values()), 10), "no match for the puts"
        pubs[keys.ALERTS].put(alert_payload)
        for pub in pubs.values():
            pub.put(b"not a message")
        pubs[keys.PERIODS].put(m.encode(alert))  # a good message on the wrong key
        status_pub = statuses.session.publisher(keys.status("sim0", "spoof"))
        status_pub.put(bridge().model_copy(update={"service": "other"}).model_dump_json())

        wanted = [*STATIC, *(topic(f"status/{s}") for s in SERVICES)]
        arrived = poll(lambda: all(client.got(t) for t in wanted), 20)
        missing = [t for t in wanted if not client.got(t)]
        assert arrived, (
            f"nothing on {missing} in 20 s after the run started; advertised "
            f"{sorted(client.channels)}; bridge {bridge().counters}; "
            f"bridge log {log_of(procs['foxglove'])[-2000:]}"
        )

        # the envelope: 1 ms buckets on the sample grid, min <= mean <= max
        env = [json.loads(p) for _, p in client.got(topic("raw/envelope"))]
        e = env[-1]
        assert e["duration_s"] == pytest.approx(1e-3)
        assert e["min_nm"] <= e["mean_nm"] <= e["max_nm"] and 0 < e["coverage"] <= 1
        starts = [x["t_s"] for x in env if x["run_id"] == e["run_id"]]
        steps = np.round(np.diff(starts) / 1e-3, 6)
        assert np.all(steps >= 1) and np.all(steps == np.round(steps)), steps[:20]
        # the frequency response: one drive frequency of the sweep a point (but for the
        # odd period that straddles a step, which the featurizer gives a frequency between)
        resp = [json.loads(p) for _, p in client.got(topic("periods/response"))]
        grid = np.arange(SWEEP_HZ[0], SWEEP_HZ[1] + 1, SWEEP_HZ[2])
        on_grid = [x for x in resp if np.min(np.abs(grid - x["drive_frequency_hz"])) < 1.0]
        between = [x for x in resp if x not in on_grid]
        assert sum(x["periods"] for x in between) <= 0.01 * sum(x["periods"] for x in resp), [
            (x["drive_frequency_hz"], x["periods"]) for x in between
        ]
        r = max(on_grid[-10:], key=lambda x: x["periods"])
        assert set(r["harmonics_nm"]) == {"h1", "h2", "h6", "h17"} and r["amplitude_nm"] > 0
        # the envelope's half range is the oscillation's amplitude (plus noise) at the
        # same frequency, measured two ways from the same samples
        same = [x for x in env if abs(x["drive_frequency_hz"] - r["drive_frequency_hz"]) < 1]
        assert same, f"no envelope point at {r['drive_frequency_hz']} Hz"
        half = np.median([(x["max_nm"] - x["min_nm"]) / 2 for x in same])
        assert 0.9 * r["amplitude_nm"] < half < 1.3 * r["amplitude_nm"], (half, r)
        flags = json.loads(client.got(topic("modes/flags"))[-1][1])
        assert 0 <= flags["mode2_probability"] <= 1 and isinstance(flags["mode3_active"], bool)
        # the alert as published, byte for byte, and in words in the log
        assert bytes(alert_payload) in [p for _, p in client.got(topic("alerts"))]
        logs = b"".join(p for _, p in client.got(topic("log")))
        assert b"mode 2 ON" in logs and b"166.000 kHz" in logs and b"started" in logs, logs[-500:]
        st = json.loads(client.got(topic("status/featurizer"))[-1][1])
        assert st["service"] == "featurizer" and st["schema_name"] == "afm.Status"

        # the bad payloads: counted by reason, and the bridge goes on
        def counted() -> dict[str, int]:
            c = bridge().counters
            return {k: v for k, v in c.items() if k.startswith("rejected_")}

        want = {
            "rejected_raw_bad_magic",
            "rejected_periods_bad_magic",
            "rejected_modes_bad_magic",
            "rejected_alerts_bad_magic",
            "rejected_periods_unexpected_type",
            "rejected_status_key_mismatch",
        }
        assert poll(lambda: want <= set(counted()), 10), f"counted {counted()}"
        assert topic("status/spoof") not in client.channels
        # every payload accounted for once, whatever the load did to the bridge
        c = bridge().counters
        for stream in ("raw", "periods", "modes", "alerts", "status", "run"):
            fates = sum(c.get(f"{stream}_{f}", 0) for f in ("unwatched", "thinned", "dropped"))
            assert c[f"{stream}_received"] == fates + c[f"{stream}_queued"], (stream, c)
        assert c["published_raw"] > 0 and c["raw_queued"] > c.get("raw_dropped", 0), c

        # nobody watching: the bridge lets raw, periods and modes go (no more of them
        # reaches the process); status and alerts it still takes
        client.close()
        time.sleep(2)  # statuses come once a second: two of them after it let go
        before = bridge().counters
        time.sleep(3)
        after = bridge().counters
        for stream in ("raw", "periods", "modes"):
            key = f"{stream}_received"
            assert after[key] == before[key], f"{stream} still received, unwatched"
        assert after["status_received"] > before["status_received"]
        for name in ("foxglove", "fpga_sim", "featurizer", "inference"):
            proc = procs[name]
            assert proc.poll() is None, f"{name} exited {proc.returncode}: {log_of(proc)[-2000:]}"
        assert stop(procs["foxglove"]) == 0, log_of(procs["foxglove"])[-2000:]
    finally:
        if client is not None:
            client.close()
        statuses.close()
        for p in procs.values():
            if p.poll() is None:
                stop(p)


@pytest.mark.slow
def test_a_taken_port_is_refused_with_exit_2() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        cmd = [*bridge_cmd(free_endpoint()), "--port", str(port)]
        proc = start(cmd)
        assert proc.wait(timeout=30) == 2
        assert f"cannot serve on 127.0.0.1:{port}" in log_of(proc)


@pytest.mark.slow
def test_write_layout(tmp_path) -> None:
    out = tmp_path / "layout.json"
    proc = start([*bridge_cmd(free_endpoint()), "--write-layout", str(out)])
    assert proc.wait(timeout=30) == 0, log_of(proc)
    text = out.read_text()
    layout = json.loads(text)
    assert layout["version"] == 1
    for t in (topic("raw/envelope"), topic("periods/response"), topic("modes/flags"), topic("log")):
        assert t in text


# --- the views, no network ------------------------------------------------------------

FS = 25e6


def chunk(
    k: int, n: int = 65536, f: float = 166e3, run: str = "r1"
) -> tuple[m.RawChunk, np.ndarray]:
    """Chunk k of a run: a 10 nm sine at f, 1000 counts of 0.01 nm (1 mV a count, 10 nm/V)."""
    i = np.arange(k * n, (k + 1) * n)
    samples = np.round(1000 * np.sin(2 * np.pi * f * i / FS)).astype(np.int16)
    msg = m.RawChunk.make(
        instrument="sim0",
        run_id=run,
        seq=k,
        t_ns=10**18 + round((k + 1) * n / FS * 1e9),
        first_sample=k * n,
        n_samples=n,
        sample_rate_hz=FS,
        adc_bits=16,
        volts_per_lsb=1e-3,
        nm_per_volt=10.0,
        drive_frequency_hz=f,
        drive_phase_rad=0.0,
        drive_amplitude_nm=1.0,
        sweep_step=0,
    )
    return msg, samples


def test_envelope_buckets_lie_on_the_sample_grid_and_say_what_they_missed() -> None:
    env = views.Envelope(1000)  # 1 ms: 25000 samples
    points = []
    for k in range(10):
        if k != 5:  # one chunk lost (2.6 ms): buckets 13 and 15 partial, 14 empty
            points += env.add(*chunk(k))
    got = {round(p.t_s * 1e3): p for _, p in points}
    assert sorted(got) == [b for b in range(26) if b != 14]
    assert all(got[b].coverage == 1.0 for b in got if b not in (13, 15))
    assert got[13].samples == 5 * 65536 - 13 * 25000  # up to the end of chunk 4
    assert got[15].samples == 16 * 25000 - 6 * 65536  # from the start of chunk 6
    # min/max are the sine's extremes (10 nm), whatever the decimation; its mean is ~0
    assert all(
        p.max_nm == pytest.approx(10.0) and p.min_nm == pytest.approx(-10.0) for p in got.values()
    )
    assert abs(got[3].mean_nm) < 0.1
    times = [t for t, _ in points]
    assert times == sorted(set(times))
    # the log time is when the bucket's first sample was taken (chunk publish time - rest)
    assert times[0] == 10**18 and times[3] == 10**18 + 3_000_000
    # the open bucket (26, cut short by the end of chunk 9) goes with the next run's first chunk
    assert [round(p.t_s * 1e3) for _, p in env.add(*chunk(0, run="r2"))] == [26, 0, 1]


def test_envelope_refuses_a_chunk_that_would_be_a_point_a_sample() -> None:
    msg, samples = chunk(0)
    slow = msg.model_copy(update={"sample_rate_hz": 1.0})  # forged: 65536 buckets
    with pytest.raises(m.MessageError) as exc:
        views.Envelope(1000).add(slow, samples)
    assert exc.value.reason in ("too_many_points", "implausible_time")


def periods(freq: np.ndarray, first: int = 0, orders=(1, 2, 6, 17)) -> tuple[m.PeriodScalars, dict]:
    p = freq.size
    msg = m.PeriodScalars.make(
        instrument="sim0",
        run_id="r1",
        seq=0,
        t_ns=10**18,
        source_seq=0,
        n_periods=p,
        sample_rate_hz=FS,
        harmonic_orders=list(orders),
        cut="drive_phase",
    )
    idx = np.arange(first, first + p)
    arrays = {
        "period_index": idx,
        "start_sample": idx * (FS / 166e3),
        "drive_frequency_hz": freq,
        "amplitude_nm": np.full(p, 10.0, np.float32) + idx % 2,  # 10, 11, 10, 11...
        "min_deflection_nm": np.full(p, -9.0, np.float32),
        "mean_deflection_nm": np.zeros(p, np.float32),
        "harmonics_nm": np.tile(np.array([10, 0.1, 0.05, 0.01], np.float32), (p, 1)),
    }
    return msg, arrays


def test_response_is_one_point_per_drive_frequency_despite_its_last_digits() -> None:
    """Measured live: the featurizer's per-period frequency reads 164999.99998 beside
    165000.0; compared exactly, each period was a point (163 000 a second)."""
    resp = views.Response(points_per_s=100)  # 10 ms buckets: 1660 periods
    wobble = 165000.0 + np.where(np.arange(400) % 3 == 0, -1.7e-5, 0.0)
    pts = resp.add(*periods(wobble))
    pts += resp.add(*periods(np.full(400, 165500.0), first=400))
    pts += resp.flush()
    assert [p.periods for _, p in pts] == [400, 400]
    first, second = (p for _, p in pts)
    assert first.drive_frequency_hz == pytest.approx(165000.0, abs=1e-4)
    assert second.drive_frequency_hz == 165500.0 and second.first_period_index == 400
    assert first.amplitude_nm == pytest.approx(10.5)  # the mean of 10 and 11
    assert first.harmonics_nm == pytest.approx({"h1": 10, "h2": 0.1, "h6": 0.05, "h17": 0.01})


def test_response_cuts_a_long_step_into_buckets_of_sample_time() -> None:
    resp = views.Response(points_per_s=100)
    pts = resp.add(*periods(np.full(5000, 165000.0))) + resp.flush()  # 30.1 ms of periods
    counts = [p.periods for _, p in pts]  # 1660 periods of 150.6 samples in 10 ms
    assert len(counts) == 4 and sum(counts) == 5000
    assert all(abs(n - 1660) <= 1 for n in counts[:3])


def test_response_refuses_nan() -> None:
    msg, arrays = periods(np.full(10, 165000.0))
    arrays["amplitude_nm"][3] = np.nan
    with pytest.raises(m.MessageError) as exc:
        views.Response().add(msg, arrays)
    assert exc.value.reason == "not_finite"


def flags(source: str, p: dict[str, list[float]], on: dict[str, list[bool]]) -> m.ModeFlags:
    return m.ModeFlags(
        probability=p,
        active=on,
        threshold=dict.fromkeys(p, 0.5),
        alert_source=source,
        units=[],
        activation=[[] for _ in next(iter(p.values()))],
    )


def test_mode_flags_show_the_alert_source_of_the_last_window() -> None:
    both = flags(
        "both",
        {"qrnn": [0.9, 0.8], "harmonic": [0.7, 0.6], "ptp": [0.1, 0.1]},
        {"qrnn": [True, True], "harmonic": [True, False], "ptp": [False, False]},
    )
    one = flags("qrnn", {"qrnn": [0.2, 0.9]}, {"qrnn": [False, True]})
    msg = m.Modes.make(
        instrument="sim0",
        run_id="r1",
        seq=0,
        t_ns=10**18,
        n_windows=2,
        period_index=[10, 20],
        drive_frequency_hz=[165e3, 165.5e3],
        source_seq=[0, 0],
        source_t_ns=[0, 0],
        raw_seq=[0, 0],
        mode2=both,
        mode3=one,
        forecast_nrmse=[None, 0.05],
        forecast_lag_periods=[None, 0],
        rule="test",
        model="test",
    )
    t, v = views.mode_flags(msg)
    assert t == 10**18 and v.period_index == 20 and v.drive_frequency_hz == 165.5e3
    # both: the weaker probability, and both flags (harmonic is off in the last window)
    assert v.mode2_probability == 0.6 and v.mode2_active is False
    assert v.mode2_active_share == 0.5 and v.mode2_probabilities["ptp"] == 0.1
    assert v.mode3_probability == 0.9 and v.mode3_active is True and v.forecast_nrmse == 0.05
    assert views.ModeFlagsView.json_schema()["title"] == "afm.view.ModeFlags"
    assert "$defs" not in views.ModeFlagsView.json_schema()  # flat: every field plottable


def test_rate_gate_lets_bursts_through_and_holds_the_rate() -> None:
    gate = views.RateGate(100)  # burst: 10
    assert sum(gate.take(0.0) for _ in range(50)) == 10
    taken = sum(gate.take(1.0 + i / 1000) for i in range(1000))  # 1000 a second for 1 s
    assert 100 <= taken <= 111
