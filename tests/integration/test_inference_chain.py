"""fpga_sim -> featurizer -> inference -> afm alerts, as processes over Zenoh on loopback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from afm_core import keys, pipeline
from afm_core import messages as m
from afm_core.model.predictor import DEFAULT_MODEL
from services.bench import stream_commands
from tests.helpers import Tap, log_of
from tests.integration.test_stream import free_endpoint, start, stop
from tests.unit.test_inference import build_tiny_model

# dataset1, y = 0.0063, forward from below the tapping branch (0.990) past its end: mode 2
# (RMS(q2)/RMS(q1) >= 1e-2) from Omega 1.018 to 1.054, inactive from 1.056 on. Steps of
# 332 Hz (Omega 0.002), 0.5 ms each (83 periods; 8 windows at --thin 10).
STEP_HZ = 332.0
SWEEP = [
    "--start-hz", "164340", "--stop-hz", "176300", "--step-hz", str(STEP_HZ),
    "--dwell", "0.0005", "--direction", "forward",
]  # fmt: skip


def inference_cmd(endpoint: str, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        pipeline.INFERENCE.module,
        "-e",
        endpoint,
        "--log-level",
        "WARNING",
        *extra,
    ]


def alerts_cmd(endpoint: str) -> list[str]:
    return [sys.executable, "-m", "services.alerts", "-e", endpoint, "--log-level", "ERROR"]


class Chain:
    """The four processes and a listener (truth, status, modes)."""

    def __init__(self, inference_args: list[str], thin: int = 10, sweep=SWEEP) -> None:
        self.ep = ep = free_endpoint()
        cmds = stream_commands(ep, sweep, 131072)
        self.procs = {
            "fpga_sim": start(cmds["fpga_sim"]),
            "featurizer": start([*cmds["featurizer"], "--thin", str(thin)]),
            "inference": start(inference_cmd(ep, *inference_args)),
            "alerts": start(alerts_cmd(ep)),
        }
        self.listener = Tap(ep, keys.TRUTH, keys.MODES, keys.RUN_STOP, "status/*")

    def messages(self, name: str) -> list[m.Message]:
        """What the listener heard on ``name`` (truth, modes), decoded."""
        return [d.msg for d in self.listener.messages(name)]

    def drained(self, timeout: float = 30) -> None:
        """Wait until the featurizer has taken every chunk of the run and inference every
        window the featurizer published (analysed or dropped): statuses come once a
        second, so a featurizer count alone may be one from before its last chunks."""

        def done(s: Tap) -> bool:
            z, i = s.status("featurizer").counters, s.status("inference").counters
            run_stop = self.messages(keys.RUN_STOP)
            return (
                bool(run_stop)
                and z.get("chunks_ok", 0) == run_stop[-1].chunks
                and i.get("windows_analysed", 0) + i.get("dropped", 0) == z["windows_out"] > 0
            )

        self.listener.wait(done, timeout, "every chunk and window taken")

    def ready(self, timeout: float = 90) -> None:
        services = {"fpga_sim", "featurizer", "inference"}
        self.listener.wait(lambda s: all(s.status(n) for n in services), timeout, "services up")

    def close(self) -> None:
        self.listener.close()
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    """A 2 x 16 untrained model with synthetic flags at 300 points: the mechanics only."""
    path = tmp_path_factory.mktemp("model") / "model.ts"
    build_tiny_model(path)
    return path


@pytest.fixture
def chain(request):
    c = Chain(*getattr(request, "param", ([],)))
    try:
        yield c
    finally:
        c.close()


def _transitions(truth: list[m.Truth]) -> tuple[float, float]:
    """Drive frequencies of the first step with mode 2 active and the first after it without."""
    steps = sorted(truth, key=lambda t: t.step)
    on = next(i for i, t in enumerate(steps) if t.mode2_active)
    off = next(i for i in range(on, len(steps)) if not steps[i].mode2_active)
    return steps[on].drive_frequency_hz, steps[off].drive_frequency_hz


def _probe_transitions(truth: list[m.Truth]) -> tuple[float, float]:
    """Where the shipped harmonic mode-2 probe switches on and then off along the truth's
    steps, read on their steady orbits (noise-free): what the live alerts should follow."""
    from afm_core.model import flags as fl
    from afm_core.model.evaluate import steady_windows
    from afm_core.model.predictor import Predictor
    from afm_core.sim.params import preset
    from afm_core.sim.sweep import run_sweep

    steps = sorted(truth, key=lambda t: t.step)
    pred = Predictor.load()
    r = run_sweep(preset("dataset1"), np.array([t.omega for t in steps]), "forward", pred.points)
    x = steady_windows(r)
    fset = fl.FlagSet.from_dict(pred.manifest["flags"])
    on = fset.flags(fset.probabilities(fl.window_features(x, pred(x).cells)))[2]["harmonic"]
    first = int(np.argmax(on))
    after = first + int(np.argmax(~on[first:]))
    return steps[first].drive_frequency_hz, steps[after].drive_frequency_hz


#: another model for the whole-chain test (a development checkout before the shipped one)
CHAIN_MODEL = os.environ.get("AFM_CHAIN_MODEL")
# pace max outruns the model: a queue that holds the whole sweep, so that no window drops
CHAIN_ARGS = [
    "--source-mode2",
    "harmonic",
    "--queue",
    "100000",
    *(["--model", CHAIN_MODEL] if CHAIN_MODEL else []),
]


@pytest.mark.skipif(
    not (CHAIN_MODEL or DEFAULT_MODEL.exists()), reason="the shipped model is not in the tree"
)
@pytest.mark.parametrize("chain", [(CHAIN_ARGS,)], indirect=True)
def test_mode2_alerts_match_the_truth_across_the_onset(chain) -> None:
    """The shipped model's mode-2 onset and clear lie within two sweep steps of the truth."""
    chain.ready()
    assert chain.listener.control(command="start").ok
    chain.listener.wait(lambda s: s.count(keys.RUN_STOP), 60, "the run's stop")
    chain.drained()
    assert stop(chain.procs["inference"]) == 0  # SIGTERM: exits 0 (clearing nothing active)
    chain.procs["alerts"].terminate()
    out, _ = chain.procs["alerts"].communicate(timeout=20)
    assert chain.procs["alerts"].returncode == 0
    alerts = [m.Alert.model_validate_json(line) for line in out.splitlines() if line]
    mode2 = [a for a in alerts if a.mode == 2]
    assert [a.transition for a in mode2] == ["onset", "clear"], out
    truth = chain.messages(keys.TRUTH)
    on_hz, off_hz = _transitions(truth)
    # the live alerts where the shipped probe itself switches on and off on this sweep's
    # steady orbits (within two steps: the debounce, the noise); the clear also waits
    # for the jump's ringing, which outlasts several 0.5 ms steps
    probe_on, probe_off = _probe_transitions(truth)
    assert abs(mode2[0].drive_frequency_hz - probe_on) <= 2 * STEP_HZ + 1, (mode2[0], probe_on)
    assert probe_off - STEP_HZ <= mode2[1].drive_frequency_hz <= off_hz + 12 * STEP_HZ
    # and the probe against the truth: calibrated across a population of cantilevers, it
    # switches mode 2 on up to about 0.015 f0 before the resonance rule on dataset1
    # (docs/model.md: in-family mode-2 F1 0.66-0.69); the clear is the jump, for both
    assert on_hz - 0.018 * 166e3 <= probe_on <= on_hz + STEP_HZ, (probe_on, on_hz)
    assert abs(probe_off - off_hz) <= STEP_HZ + 1, (probe_off, off_hz)
    assert all(a.cause == "debounced" and a.source == "harmonic" for a in mode2)
    status = chain.listener.status("inference")
    assert status.counters.get("rejected", 0) == 0 and status.counters.get("dropped", 0) == 0
    assert status.gauges["latency_p99_ms"] > 0
    # the flag stream: every analysed window once, in order
    index = np.concatenate([mo.period_index for mo in chain.messages(keys.MODES)])
    assert np.all(np.diff(index) > 0) and index.size == status.counters["windows_analysed"]
    for name in ("featurizer", "fpga_sim"):
        assert stop(chain.procs[name]) == 0


def test_a_stream_of_other_windows_is_refused_counted_and_the_service_stays(small_model) -> None:
    """The featurizer cuts 200 points a period; the model reads 300. The windows are the
    network's input, not inference's configuration: refused and counted, the log says
    why, status says what it waits for, and it goes on serving until stopped (exit 0)."""
    ep = free_endpoint()
    cmds = stream_commands(
        ep, ["--start-hz", "166000", "--stop-hz", "166500", "--dwell", "0.002"], 131072
    )
    procs = [start(cmds["fpga_sim"]), start([*cmds["featurizer"], "--points", "200"])]
    inf = start(inference_cmd(ep, "--model", str(small_model)))
    listener = Tap(ep, "status/*")
    try:
        listener.wait(
            lambda s: all(s.status(n) for n in ("fpga_sim", "featurizer", "inference")),
            90,
            "services up",
        )
        assert listener.control(command="start").ok

        def refusing(s: Tap) -> bool:
            return s.counter("inference", "rejected_model_mismatch") >= 20

        listener.wait(refusing, 60, "inference's 20 refused windows messages")
        st = listener.status("inference")
        assert inf.poll() is None, "inference exited on a windows message"
        assert st.state.startswith("waiting: every windows message refused"), st.state
        assert st.counters.get("windows_analysed", 0) == 0
        assert stop(inf) == 0
        err = log_of(inf)
        assert "the model reads 300 points" in err and "carries 200" in err, err
        assert err.count("rejected windows (model_mismatch") <= 6  # the log is rate-limited
    finally:
        listener.close()
        for p in (*procs, inf):
            if p.poll() is None:
                p.kill()


def test_overload_drops_the_oldest_windows_and_keeps_latency_bounded(small_model) -> None:
    """A model 30 ms a batch slower behind a stream of windows at pace max (thin 10): the
    queue of 64 drops the oldest, and latency stays bounded by the queue (64 windows at
    batch 16: 4 batches), not by the backlog."""
    sweep = [*SWEEP[:-4], "--dwell", "0.002", "--direction", "forward"]  # 4x the windows
    args = ["--model", str(small_model), "--queue", "64", "--batch", "16", "--slow-ms", "30"]
    c = Chain(args, sweep=sweep)
    try:
        c.ready()
        assert c.listener.control(command="start").ok
        c.listener.wait(lambda s: s.count(keys.RUN_STOP), 60, "the run's stop")

        c.drained()
        st = c.listener.status("inference")
        counters = st.counters
        assert counters["dropped"] > 0
        assert counters["windows_analysed"] + counters["dropped"] == counters["windows_in"]
        # a window waits for the batch in progress when it arrives, then for at most
        # queue / batch batches, its own included (one more for the noise of a loaded
        # machine's batch times); without the drops the last would wait for the backlog
        per_batch_ms = counters["poll_us"] / 1e3 / counters["batches"]  # model and messages
        assert per_batch_ms >= 30
        bound = (1 + 64 / 16 + 1) * per_batch_ms + 300  # (a first call at a new batch
        # shape re-optimises the TorchScript graph: one batch can take several times more)
        backlog = counters["windows_in"] / 16 * per_batch_ms
        assert bound < backlog / 2, (bound, backlog)  # the test can tell the two apart
        # the queue's bound, with room for a machine running other work beside it (p99
        # 1.38 s against a bound of 0.59 s with a second test suite running), and always
        # well under what waiting for the backlog would take
        limit = min(3 * bound, backlog / 2)
        assert st.gauges["latency_p99_ms"] < limit, (st.gauges, bound, backlog)
        assert stop(c.procs["inference"]) == 0
    finally:
        c.close()


def test_afm_alerts_prints_the_instrument_state() -> None:
    ep = free_endpoint()
    cmds = stream_commands(ep, SWEEP, 131072)
    fpga = start(cmds["fpga_sim"])
    try:
        listener = Tap(ep, "status/*")
        listener.wait(lambda s: s.status("fpga_sim"), 60, "fpga_sim's status")
        listener.close()
        proc = start([*alerts_cmd(ep), "--state"])
        line = proc.stdout.readline()
        assert json.loads(line)["state"] == "idle"
        assert stop(proc) == 0
    finally:
        fpga.kill()


def test_alert_client_iterates_alerts_and_counts_garbage() -> None:
    """AlertClient as an iterator, on a peer that publishes alerts by hand."""
    from afm_core.client import AlertClient
    from afm_core.transport import Session, TransportConfig

    ep = free_endpoint()
    with Session(TransportConfig(listen=[ep])) as pub_session:
        pub = pub_session.publisher(keys.key("sim0", keys.ALERTS))
        client = AlertClient(TransportConfig(connect=[ep], listen=["tcp/127.0.0.1:0"]))
        alert = m.Alert.make(
            instrument="sim0",
            run_id="r",
            seq=0,
            t_ns=1,
            mode=2,
            transition="onset",
            cause="debounced",
            drive_frequency_hz=169e3,
            period_index=100,
            confirmed_period_index=120,
            window_t_ns=1,
            probability=0.9,
            probabilities={"qrnn": 0.9},
            source="qrnn",
            debounce_windows=3,
            threshold_on={"qrnn": 0.6},
            threshold_off={"qrnn": 0.55},
            rule="test",
        )
        got = []
        deadline = time.monotonic() + 20
        try:
            while not got and time.monotonic() < deadline:  # until the peers have met
                pub.put(b"not a message")
                pub.put(m.encode(alert))
                got = [a for a in [client.get(timeout=0.2)] if a is not None]
            assert got, "the peers did not meet"
            # Garbage now, after the peers have met: the earlier ones may have
            # gone out before the subscription reached the publisher.
            pub.put(b"not a message")
            pub.put(m.encode(alert))
            for a in client:  # the iterator form
                got.append(a)
                if a.seq == 1:
                    break
                pub.put(m.encode(alert.model_copy(update={"seq": 1})))
        finally:
            client.close()
        assert got[0] == alert and got[-1].seq == 1, got
        assert client.rejected >= 1, (client.received, client.rejected)


@pytest.mark.slow
def test_bench_pipeline_prints_its_measurements(small_model) -> None:
    """afm bench pipeline, briefly: JSON with latencies of every analysed window."""
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "bench",
            "pipeline",
            "--seconds",
            "1",
            "--thin",
            "1000",
            "--sample-rate",
            "25e6",
            "--inference",
            f"--model {small_model} --forecast-every 0",
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    # a smoke test of the command, not a measure: 179 windows here on a quiet machine,
    # 13 once in CI beside other work (raw lost on the way)
    assert got["windows_published"] > 0 and got["windows_analysed"] > 0
    assert got["windows_with_latency"] == got["windows_analysed"]
    lat = got["latency_raw_to_modes"]
    assert 0 < lat["p50_ms"] <= lat["p99_ms"] <= lat["max_ms"]
    assert got["latency_windows_to_modes"]["p50_ms"] <= lat["p50_ms"]
    mem = got["resident_memory"]
    for service in ("fpga_sim", "featurizer", "inference"):
        rss = mem[service]["rss"]
        assert 20 < rss["start_mb"] <= rss["max_mb"] < 2000, mem
        assert 0 < mem[service]["pss"]["end_mb"] <= rss["end_mb"] + 1, mem
    assert mem["total_pss_end_mb"] == pytest.approx(
        sum(mem[s]["pss"]["end_mb"] for s in ("fpga_sim", "featurizer", "inference")), abs=0.2
    )
