"""fpga_sim: the simulated FPGA. Publishes raw chunks, truth, run start/stop and status;
answers sweep commands on the control key.

    python -m services.fpga_sim --help     (or: afm fpga-sim --help)
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import queue
import secrets
import sys
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from afm_core import keys
from afm_core import messages as m
from afm_core.about import software_version
from afm_core.config import ConfigError
from afm_core.sim.fpga import (
    AdcConfig,
    FpgaEmulator,
    SweepTable,
    build_table,
    build_work,
    check_sweep,
    plan_omegas,
    transient_tolerance_nm,
)
from afm_core.sim.params import SimParams, preset
from afm_core.sim.scan import SampleSpec, ScanTable, build_scan, check_scan, scan_work
from afm_core.sim.scanner import ScanEmulator
from afm_core.sim.truth import rule as truth_rule
from afm_core.transport import Session, TransportConfig
from services._runner import (
    RejectLog,
    StatusBeat,
    Stopper,
    add_transport_args,
    service_cli,
)
from services._settings import add_settings, settings_of
from services._sim_args import add_sim_params, progress_bars, sim_params

log = logging.getLogger("afm.fpga_sim")
SERVICE = "fpga_sim"


class FpgaSimSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    instrument: str = keys.DEFAULT_INSTRUMENT
    sim: SimParams = Field(default_factory=lambda: preset("dataset1"))
    sweep: m.SweepPlan = m.SweepPlan()
    adc: AdcConfig = AdcConfig()
    pace: Annotated[
        Literal["realtime", "max"],
        Field(
            description="realtime: an instrument's clock, which never waits (what a link "
            "cannot take is dropped and counted); max: a test bench, as fast as the slowest "
            "subscriber takes it, nothing lost"
        ),
    ] = "realtime"
    exit_when_done: Annotated[bool, Field(description="Exit after the sweep's repeats")] = False
    autostart: Annotated[bool, Field(description="Start a run at once")] = True
    drop_chunks: Annotated[
        list[int], Field(description="Fault injection: raw chunk seqs not to publish")
    ] = []
    fifo_chunks: Annotated[
        int,
        Field(
            description="Chunks the emulated DMA FIFO holds: a loop further behind its "
            "sample clock than this drops the chunks it missed (an overrun, counted)",
            ge=1,
        ),
    ] = 32
    wait_for: Annotated[
        list[str],
        Field(
            description="Before the first run: the services whose status beat must be heard "
            "(each declares its subscriptions before its first beat), and a raw subscriber "
            "matched, so no consumer misses the run's start"
        ),
    ] = []
    wait_s: Annotated[
        float, Field(description="The longest that wait lasts; then the run starts anyway", ge=0)
    ] = 60.0
    truth: Annotated[
        Literal["resonance", "ratio"],
        Field(
            description="What the truth's mode2_active/mode3_active mean: resonance (the "
            "mode amplified by its internal resonance, docs/truth.md) or ratio (RMS(q_i)/"
            "RMS(q1) above a fixed cut, the old rule)"
        ),
    ] = "resonance"
    transients: Annotated[
        bool,
        Field(
            description="Play the motion after every frequency step until it settles, "
            "integrated at start-up (seconds); false: each step plays its steady orbit "
            "from its first sample"
        ),
    ] = True
    scan: Annotated[
        bool,
        Field(
            description="Scan the sample (--sample-*) instead of playing the sweep: the drive "
            "is set on afm/<instrument>/drive to a frequency of the sample's grid "
            "(--sample-grid-hz; none: the sweep's start, stop and step)"
        ),
    ] = False
    sample: SampleSpec = SampleSpec()
    max_sweep_mib: Annotated[
        float,
        Field(
            description="Memory a sweep's orbits, step buffers and transients may hold, MiB "
            "(transients counted as if no step settled): a sweep of more steps is refused "
            "before anything is computed",
            gt=0,
        ),
    ] = 1024.0

    @model_validator(mode="after")
    def _playable(self) -> FpgaSimSettings:
        check_playable(self)
        return self

    @property
    def sweep_budget(self) -> int:
        return int(self.max_sweep_mib * (1 << 20))


def scan_plan(settings: FpgaSimSettings) -> m.SweepPlan:
    """The frequencies a scan's drive may be set to, as a one-way sweep plan (the
    sample's grid, else the sweep's start, stop and step)."""
    grid = settings.sample.grid_hz
    update: dict = {"direction": "forward"}
    if grid is not None:
        update |= {"start_hz": grid[0], "stop_hz": grid[1], "step_hz": grid[2]}
    return settings.sweep.model_copy(update=update)


def check_playable(settings: FpgaSimSettings) -> int:
    """Refuse, before anything is computed, what this instrument cannot play (ValueError
    naming the field); the progress units computing it will count."""
    s = settings
    if not s.scan:
        check_sweep(s.sim, s.adc, s.sweep, s.sweep_budget, s.transients)
        return build_work(s.sim, s.sweep, s.transients)
    plan = scan_plan(s)
    n = check_sweep(s.sim, s.adc, plan, s.sweep_budget)
    grid = plan_omegas(s.sim, plan) * s.sim.f0_hz
    check_scan(s.sample, grid, s.sweep_budget, s.adc.sample_rate_hz, s.adc.chunk_samples)
    return scan_work(n, len(s.sample.materials))


class Pacer:
    """Real-time pacing: waits until a sample's time has come (``max`` never waits)."""

    def __init__(
        self,
        mode: str,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.mode, self._clock, self._sleep = mode, clock, sleep
        self._t0 = clock()

    def restart(self) -> None:
        self._t0 = self._clock()

    def elapsed(self) -> float | None:
        """Seconds of the sample clock since the run started (None: ``max`` has none)."""
        return None if self.mode == "max" else self._clock() - self._t0

    def wait_until(self, seconds_since_start: float) -> None:
        if self.mode == "max":
            return
        delay = self._t0 + seconds_since_start - self._clock()
        if delay > 0:
            self._sleep(delay)


def compute_table(
    settings: FpgaSimSettings,
    quiet: bool = False,
    progress: Callable[[int], None] | None = None,
) -> SweepTable | ScanTable:
    """The steady orbits of the settings' sweep and their transients, or with ``scan``
    the sample's orbits and transitions (a progress bar on
    stderr unless ``quiet``, or ``progress`` called with 1 after every step's orbit and
    transient); ValueError if some frequency has none (NaN orbits, whose Truth would end
    the service at its first tick). The transients use both cores: nothing plays while a
    sweep is computed (a run is refused until it is in force)."""
    total = check_playable(settings)
    progress = progress or progress_bars(quiet)("orbits and transients", total)
    if settings.scan:
        scan = build_scan(
            settings.sim,
            plan_omegas(settings.sim, scan_plan(settings)),
            settings.sample,
            transient_tolerance_nm(settings.adc),
            settings.adc.orbit_points,
            progress=progress,
            rule=truth_rule(settings.truth),
            workers=2,
        )
        if not np.isfinite(scan.orbit_nm).all():
            raise ValueError("no steady orbit at some of its frequencies")
        return scan
    table = build_table(
        settings.sim,
        settings.sweep,
        settings.adc.orbit_points,
        progress=progress,
        rule=truth_rule(settings.truth),
        adc=settings.adc if settings.transients else None,
        workers=2,
    )
    if not (np.isfinite(table.table_nm).all() and np.isfinite(table.result.rms_q).all()):
        raise ValueError("no steady orbit at some of its frequencies")
    return table


class Cancelled(Exception):  # noqa: N818 (a request, not a bug)
    """A sweep computation stopped by a cancel command (or the service stopping)."""


class SweepJob:
    """A sweep's orbits, computed on their own thread: the control loop answers at once
    and keeps the clock; the loop puts the table in force when :attr:`done`."""

    def __init__(self, settings: FpgaSimSettings, steps: int) -> None:
        self.settings, self.steps = settings, steps
        self.computed = 0
        self.table: SweepTable | ScanTable | None = None
        self.error: str | None = None
        self._cancel = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sweep-orbits", daemon=True)
        self._thread.start()

    def _step(self, n: int) -> None:
        if self._cancel.is_set():
            raise Cancelled
        self.computed += n

    def _run(self) -> None:
        t0 = time.monotonic()
        try:
            self.table = compute_table(self.settings, quiet=True, progress=self._step)
            log.info("sweep computed in %.1f s", time.monotonic() - t0)
        except Cancelled:
            self.error = f"cancelled after {self.computed} of {self.steps} orbits and transients"
        except Exception as exc:  # NaN orbits, memory: the sweep is not put in force
            self.error = f"sweep refused: {exc}"
            log.warning("sweep not put in force: %s", exc)

    @property
    def done(self) -> bool:
        return not self._thread.is_alive()

    @property
    def progress(self) -> float:
        return min(1.0, self.computed / max(self.steps, 1))

    def cancel(self, wait_s: float = 10.0) -> None:
        self._cancel.set()
        self._thread.join(wait_s)


class Command:
    """A control request between Zenoh's thread and the loop. Either the loop takes it
    (and its caller gets the reply) or the caller gives up first (and the loop never
    carries it out): a command is never applied after its caller was told it failed."""

    def __init__(self, req: m.ControlRequest | m.DriveRequest | None, drive: bool = False) -> None:
        self.req, self.drive = req, drive
        self.reply: m.ControlReply | m.DriveReply | None = None
        self.answered = threading.Event()
        self._lock = threading.Lock()
        self._state = "queued"

    def _move(self, to: str) -> bool:
        with self._lock:
            if self._state != "queued":
                return False
            self._state = to
            return True

    def take(self) -> bool:
        """The loop's: True if the caller still waits (then answer it)."""
        return self._move("taken")

    def abandon(self) -> bool:
        """The caller's, on timeout: True if the loop had not taken it (it never will)."""
        return self._move("abandoned")

    def answer(self, reply: m.ControlReply | m.DriveReply) -> None:
        self.reply = reply
        self.answered.set()


class FpgaSim:
    """The service: a session, the emulator, and the loop that paces it."""

    def __init__(
        self,
        settings: FpgaSimSettings,
        session: Session,
        pacer: Pacer,
        table: SweepTable | ScanTable,
        quiet: bool = True,
    ) -> None:
        self.settings, self.session, self.pacer = settings, session, pacer
        self.table, self.quiet = table, quiet
        inst = settings.instrument
        self.counters: Counter[str] = Counter()
        self.pubs = {
            name: session.publisher(keys.key(inst, name))
            for name in (keys.TRUTH, keys.RUN_START, keys.RUN_STOP)
        }
        # On the sample clock raw never blocks: a chunk a link cannot take in time is
        # dropped for that link (its consumer sees the seq gap), and no subscriber can
        # slow the clock. Paced "max" (a test bench, no clock) it goes as fast as the
        # slowest subscriber takes it, and loses nothing.
        self.pubs[keys.RAW] = session.publisher(
            keys.key(inst, keys.RAW), block=settings.pace == "max"
        )
        self.run_start: m.RunStart | None = None
        self._runs = 0
        self.emu: FpgaEmulator | ScanEmulator | None = None
        self.run_id = ""
        self.state = "idle"
        self._commands: queue.Queue[Command] = queue.Queue()
        self._drive_log = RejectLog(log, "drive request")
        self.job: SweepJob | None = None  # a sweep being computed
        self.sweep_error: str | None = None  # why the last accepted sweep is not in force
        session.queryable(keys.key(inst, keys.CONTROL), self._on_query)
        session.queryable(keys.key(inst, keys.STATE), self._on_state)
        session.queryable(keys.key(inst, keys.DRIVE), self._on_drive)

    # --- control -------------------------------------------------------------------
    #: the longest a caller waits for the loop (which answers within a chunk); a command
    #: not taken by then is never carried out, and the caller is told so
    ANSWER_S = 2.0

    def _on_query(self, payload: bytes) -> bytes:
        """Zenoh's thread: hand the command to the loop and wait for its answer."""
        try:
            req = m.ControlRequest.model_validate_json(payload)
        except Exception as exc:
            self.counters["control_rejected"] += 1
            return self._reply(False, f"bad request: {exc}").model_dump_json().encode()
        return self._through_loop(Command(req), lambda error: self._reply(False, error))

    def _through_loop(self, cmd: Command, refused: Callable[[str], BaseModel]) -> bytes:
        """Zenoh's thread: hand ``cmd`` to the loop, wait for its answer (``refused``
        makes the reply of one the loop did not take in time)."""
        self._commands.put(cmd)
        if not cmd.answered.wait(self.ANSWER_S) and cmd.abandon():
            self.counters["control_unanswered"] += 1
            error = f"not carried out: the service did not take it within {self.ANSWER_S} s"
            return refused(error).model_dump_json().encode()
        cmd.answered.wait()  # taken: its reply is a moment away
        assert cmd.reply is not None
        return cmd.reply.model_dump_json().encode()

    def _on_drive(self, payload: bytes) -> bytes:
        """Zenoh's thread: a drive request (none: a read), carried out by the loop at
        once and in force from the next chunk."""
        req: m.DriveRequest | None = None
        if payload:
            try:
                req = m.DriveRequest.model_validate_json(payload)
            except Exception as exc:
                self.counters["drive_rejected"] += 1
                self._drive_log("bad_request", str(exc).splitlines()[0])
                reply = m.DriveReply(ok=False, run_id=self.run_id, error=f"bad request: {exc}")
                return reply.model_dump_json().encode()
        return self._through_loop(
            Command(req, drive=True),
            lambda error: m.DriveReply(ok=False, run_id=self.run_id, error=error),
        )

    def _drive(self, req: m.DriveRequest | None) -> m.DriveReply:
        """The loop's: set (or read) the drive of the running scan."""
        self.counters["drive_reads" if req is None else "drive_requests"] += 1
        emu = self.emu
        if not isinstance(emu, ScanEmulator) or self.state != "running":
            why = "no sample is scanned (fpga_sim --scan)" if not self.settings.scan else (
                "no run: start one first")  # fmt: skip
            return m.DriveReply(ok=False, run_id=self.run_id, error=why)
        reply = emu.drive(req)
        if not reply.ok:
            self.counters["drive_refused"] += 1
        return reply

    def _on_state(self, payload: bytes) -> bytes:
        """Zenoh's thread: the state, read only (whatever the query carries)."""
        self.counters["state_queries"] += 1
        return self._reply(True).model_dump_json().encode()

    def _reply(self, ok: bool, error: str | None = None) -> m.ControlReply:
        job = self.job
        return m.ControlReply(
            ok=ok,
            state=self.state,
            run_id=self.run_id,
            sweep=self.settings.sweep,
            error=error,
            run_start=self.run_start if self.state == "running" else None,
            pending_sweep=job.settings.sweep if job is not None else None,
            pending_progress=job.progress if job is not None else None,
            sweep_error=self.sweep_error,
        )

    def _handle(self, req: m.ControlRequest) -> m.ControlReply:
        self.counters[f"control_{req.command}"] += 1
        self.poll_job()
        job = self.job
        if req.command == "state":
            return self._reply(True)
        if req.command == "cancel":
            if job is None:
                return self._reply(False, "no sweep is being computed")
            job.cancel()
            self.poll_job()
            return self._reply(True)
        if job is not None and req.command in ("start", "set_sweep"):
            return self._reply(
                False,
                f"a sweep is being computed ({job.computed} of {job.steps} orbits and "
                "transients): "
                "wait for it, or cancel",
            )
        if req.command == "start":
            if self.state == "running":
                return self._reply(False, "already running; stop first")
            self.start_run()
            return self._reply(True)
        if req.command == "stop":
            if self.state != "running":
                return self._reply(False, "not running")
            self.stop_run("stopped", "control: stop")
            return self._reply(True)
        # set_sweep: checked here, before anything is computed; computed off the loop
        if req.sweep is None:
            return self._reply(False, "set_sweep needs a sweep")
        if self.state == "running":
            return self._reply(False, "stop the run before changing the sweep")
        if self.settings.scan and self.settings.sample.grid_hz is not None:
            return self._reply(
                False, "scanning a sample: its drive grid is the sample's (--sample-grid-hz)"
            )
        settings = self.settings.model_copy(update={"sweep": req.sweep})
        try:
            work = check_playable(settings)
        except ValueError as exc:
            return self._reply(False, f"sweep refused: {exc}")
        self.sweep_error = None
        self.job = SweepJob(settings, work)
        log.info("sweep accepted: computing %d orbits and transients", work)
        return self._reply(True)

    def poll_job(self) -> None:
        """Put a computed sweep in force (or note why not) once its job is done."""
        job = self.job
        if job is None or not job.done:
            return
        self.job = None
        if job.table is None:
            self.sweep_error = job.error
            self.counters["sweeps_not_in_force"] += 1
            return
        self.settings, self.table = job.settings, job.table
        self.counters["sweeps_in_force"] += 1

    def gauges(self) -> dict[str, float]:
        """Status gauges: the sample rate it should keep, the drive frequency now (while a
        run plays) and a pending sweep's progress (absent when none)."""
        out = {"sample_rate_hz": self.settings.adc.sample_rate_hz}
        emu = self.emu
        if emu is not None and self.state == "running":
            out["drive_frequency_hz"] = emu.frequency_hz()
        job = self.job
        if job is not None:
            out["sweep_progress"] = job.progress
        return out

    # --- runs ----------------------------------------------------------------------
    def start_run(self) -> None:
        s = self.settings
        self.run_id = time.strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]
        seed = secrets.randbits(63) if s.adc.seed is None else s.adc.seed + self._runs
        self._runs += 1
        if isinstance(self.table, ScanTable):
            self.emu = ScanEmulator(self.table, s.adc, s.sample, s.instrument, self.run_id, seed)
        else:
            self.emu = FpgaEmulator(self.table, s.adc, s.sweep, s.instrument, self.run_id, seed)
        config = json.loads(s.model_dump_json())
        config["adc"]["seed"] = seed  # this run's noise, reproducible from its record

        start = m.RunStart.make(
            instrument=s.instrument,
            run_id=self.run_id,
            seq=0,
            t_ns=time.time_ns(),
            software_version=software_version(),
            sample_rate_hz=s.adc.sample_rate_hz,
            chunk_samples=s.adc.chunk_samples,
            config=config,
        )
        self.run_start = start
        self.pubs[keys.RUN_START].put(m.encode(start))
        self.state = "running"
        self.pacer.restart()
        self.counters["runs"] += 1
        if isinstance(self.emu, ScanEmulator):
            nx, ny = s.sample.pixels
            what = f"a {nx} x {ny} scan of {', '.join(m.name for m in s.sample.materials)}"
        else:
            what = f"{self.table.result.n_steps} steps"
        log.info("run %s started: %s, %d chunks a step", self.run_id, what,
                 self.emu.chunks_per_step)  # fmt: skip

    def stop_run(self, status: str, reason: str) -> None:
        if self.emu is None:
            return
        stop = m.RunStop.make(
            instrument=self.settings.instrument,
            run_id=self.run_id,
            seq=0,
            t_ns=time.time_ns(),
            status=status,
            reason=reason,
            chunks=self.emu.chunk,
            samples=self.emu.sample,
            overrun_samples=self.emu.overrun_samples,
        )
        self.pubs[keys.RUN_STOP].put(m.encode(stop))
        self.state = "idle"
        log.info("run %s %s (%s): %d chunks", self.run_id, status, reason, self.emu.chunk)

    def tick(self) -> None:
        """One chunk of the running emulator (and its truth), on the sample clock.

        A chunk is handed over once its last sample has been taken. A loop that has
        fallen more than ``fifo_chunks`` behind the clock (the machine was busy) drops
        the chunks it missed, as a DMA FIFO overruns: counted here (``overruns``,
        ``overrun_samples``) and in the next chunk, which starts after them."""
        emu = self.emu
        assert emu is not None
        adc = self.settings.adc
        n, fs = adc.chunk_samples, adc.sample_rate_hz
        now = self.pacer.elapsed()
        if now is not None:
            behind = math.floor(now * fs / n) - (emu.sample // n + 1)
            if behind > self.settings.fifo_chunks:
                emu.skip(behind)
                self.counters["overruns"] += 1
                self.counters["overrun_chunks"] += behind
                self.counters["overrun_samples"] += behind * n
                if emu.done:
                    self.stop_run("completed", self._done_reason())
                    return
        self.pacer.wait_until((emu.sample + n) / fs)
        t0 = time.perf_counter()
        outputs = emu.frames(time.time_ns())
        t1 = time.perf_counter()
        for name, msg, payload in outputs:
            if name == keys.RAW and msg.seq in self.settings.drop_chunks:
                self.counters["raw_dropped_on_purpose"] += 1
                continue
            self.pubs[name].put(payload)
            self.counters[f"{name}_published"] += 1
        t2 = time.perf_counter()
        self.counters["generate_us"] += int(1e6 * (t1 - t0))
        self.counters["publish_us"] += int(1e6 * (t2 - t1))
        self.counters["samples_published"] = emu.sample - emu.overrun_samples
        if emu.done:
            self.stop_run("completed", self._done_reason())

    def _done_reason(self) -> str:
        if self.settings.scan:
            return f"{self.settings.sample.frames} frame(s) scanned"
        return f"{self.settings.sweep.repeats} sweep(s) done"

    def wait_for_consumers(self, stopper: Stopper) -> bool:
        """Before the first run: until every service of ``wait_for`` has beaten (heard on
        its status key) and the raw stream has a matching subscriber (Zenoh's matching
        status), or ``wait_s`` has passed. A restarted fpga_sim finds them at once."""
        want = set(self.settings.wait_for)
        if not want:
            return True
        heard: set[str] = set()

        def on_status(key: str, payload: bytes) -> None:
            heard.add(key.rsplit("/", 1)[-1])

        self.session.subscribe(keys.status(self.settings.instrument, "*"), on_status)
        deadline = time.monotonic() + self.settings.wait_s
        raw = self.pubs[keys.RAW]
        while not (want <= heard and raw.matched):
            if time.monotonic() >= deadline or stopper.stopped:
                log.warning(
                    "starting without %s after %.0f s",
                    sorted(want - heard) or "a raw subscriber",
                    self.settings.wait_s,
                )
                return False
            stopper.wait(0.02)
        log.info("consumers ready: %s", ", ".join(sorted(want)))
        return True

    def serve(self, stopper: Stopper) -> int:
        if self.settings.autostart:
            self.wait_for_consumers(stopper)
            self.start_run()
        while not stopper.stopped:
            try:
                cmd = self._commands.get_nowait()
                if cmd.take():
                    cmd.answer(self._drive(cmd.req) if cmd.drive else self._handle(cmd.req))
            except queue.Empty:
                self.poll_job()
            if self.state == "running":
                self.tick()
            elif self.settings.exit_when_done and self.emu is not None and self.emu.done:
                break
            else:
                stopper.wait(0.05)
        if self.state == "running":
            self.stop_run("stopped", "service stopped")
        if self.job is not None:
            self.job.cancel()
        return 0


#: flags whose field path reads badly on a command line (the sweep's and the ADC's
#: fields are flags of their own names; the rest are --field-name)
FLAGS = {
    "sweep.start_hz": "--start-hz",
    "sweep.stop_hz": "--stop-hz",
    "sweep.step_hz": "--step-hz",
    "sweep.dwell_s": "--dwell",
    "sweep.direction": "--direction",
    "sweep.repeats": "--repeats",
    "adc.sample_rate_hz": "--sample-rate",
    "adc.chunk_samples": "--chunk",
    "adc.adc_bits": "--adc-bits",
    "adc.full_scale_v": "--full-scale-v",
    "adc.nm_per_volt": "--nm-per-volt",
    "adc.snr_db": "--snr-db",
    "adc.orbit_points": "--orbit-points",
    "adc.seed": "--seed",
    "drop_chunks": "--drop-chunk",
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afm fpga-sim",
        description="The simulated FPGA: 250 MS/s int16 deflection chunks of the three-mode "
        "cantilever while the drive frequency sweeps forward and backward. --pace realtime "
        "is an instrument's clock, which never waits (what a link cannot take is dropped "
        "and counted); max is a test bench (as fast as the slowest subscriber, nothing "
        "lost). --snr-db inf: no noise.",
    )
    add_sim_params(p, config_flag="--sim-config")
    # the instrument is -i's, the simulator --preset's and --set's, autostart --idle's
    add_settings(
        p, FpgaSimSettings, SERVICE, flags=FLAGS, exclude=("instrument", "sim", "autostart")
    )
    g = p.add_argument_group("the process")
    g.add_argument("--idle", action="store_true", help="wait for a start command")
    g.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    add_transport_args(p, hub=True)
    return p


def settings_from_args(args: argparse.Namespace) -> FpgaSimSettings:
    own = {"instrument": args.instrument, "sim": sim_params(args)}
    if args.idle:
        own["autostart"] = False
    return settings_of(args, FpgaSimSettings, SERVICE, overrides=own)


#: the status key fpga_sim beats on while it computes its sweep's orbits, before it is
#: built: apart from its own, so that a status of fpga_sim still means it answers control
ORBITS = SERVICE + ".orbits"


def main(settings: FpgaSimSettings, transport: TransportConfig, quiet: bool = False) -> int:
    stopper = Stopper()
    steps = check_playable(settings)
    done = [0]
    bar = progress_bars(quiet)("orbits and transients", steps)

    def progress(n: int) -> None:
        done[0] += n
        if bar is not None:
            bar(n)

    with Session(transport) as session:
        # the orbits take seconds to a minute: afm up shows their progress meanwhile
        with StatusBeat(
            session,
            settings.instrument,
            ORBITS,
            Counter,
            lambda: "computing orbits",
            gauges=lambda: {"orbits_progress": done[0] / max(steps, 1)},
        ):
            try:
                table = compute_table(settings, quiet=True, progress=progress)
            except ValueError as exc:
                print(f"fpga_sim: error: the sweep cannot be played: {exc}", file=sys.stderr)
                return 2
        if stopper.stopped:
            return 0
        svc = FpgaSim(settings, session, Pacer(settings.pace), table)
        with StatusBeat(
            session,
            settings.instrument,
            SERVICE,
            lambda: svc.counters,
            lambda: svc.state,
            lambda: svc.run_id,
            gauges=svc.gauges,
        ):
            return svc.serve(stopper)


def cli(argv: list[str] | None = None) -> int:
    return service_cli(
        "fpga_sim",
        build_parser(),
        argv,
        settings_from_args,
        lambda a, settings, transport: main(settings, transport, a.quiet),
        hub=True,
        refused=(ConfigError, ValueError),
    )


if __name__ == "__main__":
    sys.exit(cli())
