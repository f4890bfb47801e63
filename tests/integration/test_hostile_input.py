"""One well-formed message or command, sent as a clumsy colleague or an attacker on the
same network would, through a real Zenoh network to the real services: each is refused
and counted, and the instrument goes on doing its job (periods and windows flowing,
flags analysed, the control answered at once).

One instrument serves the whole module (fpga_sim paced at 25 MS/s, featurizer, inference
on an untrained model); each test says what it sent and what it waited for.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from afm_core import keys
from afm_core import messages as m
from afm_core.transport import free_endpoint
from services.bench import stream_commands
from tests.helpers import Tap, log_of
from tests.integration.test_inference_chain import inference_cmd
from tests.integration.test_stream import start, stop
from tests.unit.test_inference import build_tiny_model

pytestmark = pytest.mark.slow

STREAM = [
    *("--pace", "realtime", "--sample-rate", "25e6", "--repeats", "0"),
    *("--start-hz", "165000", "--stop-hz", "167000", "--step-hz", "500", "--dwell", "0.02"),
]


class Instrument:
    def __init__(self, model) -> None:
        ep = free_endpoint()
        cmds = stream_commands(ep, STREAM, 65536)
        self.procs = {
            "fpga_sim": start(cmds["fpga_sim"]),
            "featurizer": start([*cmds["featurizer"], "--thin", "10"]),
            "inference": start(inference_cmd(ep, "--model", str(model), "--forecast-every", "0")),
        }
        # raw (50 MB/s) and windows: the newest of each is all a test forges from
        fast = (keys.RAW, keys.WINDOWS)
        self.listener = Tap(ep, "status/*", *fast, latest_only=fast)
        self.pub = {
            name: self.listener.session.publisher(keys.key("sim0", name))
            for name in (keys.RAW, keys.WINDOWS)
        }
        self.listener.wait(lambda s: all(s.status(n) for n in self.procs), 90, "services up")
        assert self.control(command="start").ok

    def control(self, **request) -> m.ControlReply:
        return self.listener.control(**request)

    def counter(self, service: str, name: str) -> int:
        return self.listener.counter(service, name)

    def wait_counter(self, service: str, name: str, above: int, timeout: float = 30) -> None:
        self.listener.wait(
            lambda s: s.counter(service, name) > above, timeout, f"{service} {name} past {above}"
        )

    def still_serving(self) -> None:
        """Periods, windows and analysed windows all grow again."""
        for service, name in (
            ("featurizer", "periods_out"),
            ("featurizer", "windows_out"),
            ("inference", "windows_analysed"),
        ):
            self.wait_counter(service, name, self.counter(service, name))
        for name, p in self.procs.items():
            assert p.poll() is None, f"{name} exited {p.returncode}: {log_of(p)[-2000:]}"

    def last(self, name: str) -> tuple[m.Message, dict[str, np.ndarray]]:
        """The newest message the listener heard on ``name`` (raw, windows), and its arrays."""
        self.listener.wait(lambda s: s.count(name) > 0, 30, f"a {name} message")
        d = self.listener.messages(name)[-1]
        return d.msg, d.arrays

    def close(self) -> None:
        self.listener.close()
        for p in self.procs.values():
            if p.poll() is None:
                stop(p)


@pytest.fixture(scope="module")
def instrument(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "model.ts"
    build_tiny_model(path)
    inst = Instrument(path)
    try:
        yield inst
    finally:
        inst.close()


def test_one_raw_chunk_far_ahead_is_refused_and_periods_flow(instrument) -> None:
    """Row 2: a raw chunk of the live run with seq 2**62 used to freeze the featurizer
    (every real chunk 'out of order' after it, 0 periods/s)."""
    inst = instrument
    real, _ = inst.last("raw")
    forged = real.model_copy(update={"seq": 2**62, "first_sample": 2**62})
    before = inst.counter("featurizer", "rejected_implausible")
    inst.pub[keys.RAW].put(m.encode(forged, {"samples": np.zeros(real.n_samples, np.int16)}))
    inst.wait_counter("featurizer", "rejected_implausible", before)
    inst.still_serving()
    assert inst.counter("featurizer", "resyncs") == 0


def test_one_windows_message_far_ahead_is_refused_and_modes_flow(instrument) -> None:
    """Row 3: a windows message with period_index + 2**61 used to freeze inference's
    mode states."""
    inst = instrument
    msg, arrays = inst.last("windows")
    forged = dict(arrays, period_index=arrays["period_index"] + 2**61)
    before = inst.counter("inference", "rejected_implausible")
    # seq well ahead of what inference took (this listener may lag it by many messages),
    # within what the drive allows: the periods alone are what is implausible
    ahead = msg.model_copy(update={"seq": msg.seq + 2000})
    inst.pub[keys.WINDOWS].put(m.encode(ahead, forged))
    inst.wait_counter("inference", "rejected_implausible", before)
    inst.still_serving()


def test_one_windows_message_of_another_length_leaves_inference_serving(instrument) -> None:
    """Row 1: one windows message of 150 points a period used to make inference exit 2
    ('configuration refused') and afm up stop everything."""
    inst = instrument
    msg, arrays = inst.last("windows")
    short = dict(arrays, windows=np.ascontiguousarray(arrays["windows"][:, :, ::2]))
    wrong = msg.model_copy(update={"points_per_period": 150})
    before = inst.counter("inference", "rejected_model_mismatch")
    inst.pub[keys.WINDOWS].put(m.encode(wrong, short))
    inst.wait_counter("inference", "rejected_model_mismatch", before)
    inst.still_serving()


def _rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    return kb / 1024


def _timed(inst: Instrument, **request) -> tuple[m.ControlReply, float]:
    t0 = time.monotonic()
    reply = inst.control(**request)
    return reply, time.monotonic() - t0


def test_hostile_sweeps_are_refused_at_once_naming_the_field(instrument) -> None:
    """Rows 4, 5, 12: 10**4 steps (70 s of compute and 3 GB, applied after the caller was
    told it failed), 1-2 THz (accepted, then every chunk refused downstream), an infinite
    dwell (refused after seconds as 'cannot convert float infinity to integer')."""
    inst = instrument
    assert inst.control(command="stop").ok
    in_force = inst.control(command="state").sweep
    rss = _rss_mib(inst.procs["fpga_sim"].pid)
    plan = in_force.model_dump()
    cases = {
        "step_hz": {**plan, "start_hz": 161e3, "stop_hz": 177.6e3, "step_hz": 1.66},
        "start_hz": {**plan, "start_hz": 1e12, "stop_hz": 2e12},
        "dwell_s": {**plan, "dwell_s": math.inf},
        "stop_hz": {**plan, "stop_hz": math.inf},
    }
    for field, sweep in cases.items():
        reply, took = _timed(inst, command="set_sweep", sweep=sweep)
        assert not reply.ok and field in reply.error, (field, reply)
        assert took < 2.0, f"{field}: answered in {took:.1f} s"
        assert reply.pending_sweep is None and reply.sweep == in_force
    assert json.dumps(math.inf) == "Infinity"  # what reached the service for dwell_s
    assert _rss_mib(inst.procs["fpga_sim"].pid) < rss + 50
    assert inst.control(command="state").sweep == in_force
    assert inst.control(command="start").ok
    inst.still_serving()


def test_a_long_sweep_is_computed_off_the_loop_and_can_be_cancelled(instrument) -> None:
    """Row 4: set_sweep is answered at once; while its orbits are computed the control
    answers at once with the progress; cancel stops it and nothing is applied."""
    inst = instrument
    assert inst.control(command="stop").ok
    in_force = inst.control(command="state").sweep
    long = {**in_force.model_dump(), "start_hz": 150e3, "stop_hz": 185e3, "step_hz": 100}
    reply, took = _timed(inst, command="set_sweep", sweep=long)
    assert reply.ok and reply.pending_sweep is not None and took < 2.0, (reply, took)
    state, took = _timed(inst, command="state")
    assert took < 2.0 and state.pending_sweep is not None, (state, took)
    refused = inst.control(command="start")
    assert not refused.ok and "being computed" in refused.error
    again = inst.control(command="set_sweep", sweep=long)
    assert not again.ok and "being computed" in again.error
    cancel = inst.control(command="cancel")
    assert cancel.ok and cancel.pending_sweep is None, cancel
    state = inst.control(command="state")
    assert state.sweep == in_force and state.sweep_error.startswith("cancelled"), state
    assert not inst.control(command="cancel").ok  # nothing left to cancel
    assert inst.control(command="start").ok
    inst.still_serving()


def test_one_raw_chunk_of_another_run_ends_nothing(instrument) -> None:
    """A raw chunk with another run id used to restart the featurizer's run twice and,
    through its windows, reset inference's (clearing every active mode)."""
    inst = instrument
    real, _ = inst.last("raw")
    forged = real.model_copy(update={"run_id": "forged-run", "seq": real.seq + 1})
    before = inst.counter("featurizer", "rejected_other_run")
    resets = inst.counter("inference", "resets_run_change")
    inst.pub[keys.RAW].put(m.encode(forged, {"samples": np.zeros(real.n_samples, np.int16)}))
    inst.wait_counter("featurizer", "rejected_other_run", before)
    inst.still_serving()
    assert inst.counter("inference", "resets_run_change") == resets
