"""Hold the sweet spot: a closed-loop controller that keeps mode 2 (or 3) active while a
sample is scanned, as a pure node.

It reads only what any controller may: every period's scalars (``periods``: amplitude
and harmonics 1, 6 and 17) and the drive queryable's replies, and asks for one drive
frequency at a time. What it maximises is the mode's harmonic over the fundamental,
r = |U_6| / |U_1| for mode 2 (|U_17| / |U_1| for mode 3): the signal multifrequency
AFM images with, and what the internal resonance pumps up (docs/hold.md: along a
material's tapping branch the truth's mode-2 activity begins where r passes a level of
its own, so no fixed level serves two materials, while r's maximum on the branch lies
inside the band for both). A measurement is the mean of r and of the amplitude over
``measure_periods`` periods once ``settle_periods`` have passed at the frequency asked
for; the shipped model's calibrated ``harmonic`` probe of the mode is reported beside
it (on a tapping branch it says "active" almost everywhere, docs/hold.md).

What it does (its ``state`` and counters say which, on ``status/hold``):

- **climb**: from the range's floor (below the hysteresis, where one orbit exists) one
  grid step up a measurement, the side that keeps the tapping branch. It stops where r
  passed its peak (``past_peak`` measurements below the best, the best at least
  ``peak_gain`` times the climb's lowest r: it steps back down to the best, which keeps
  the branch), where the amplitude fell (a step past the branch's end:
  ``fall_fraction`` of the last step's; it jumps back to the floor and climbs to
  ``margin_steps`` below the best), at a frequency where it held before and r is back
  (``known``), or at the top of the range (it holds at the best);
- **hold**: it stays while r stays above ``lost_fraction`` of r where it began holding;
  ``lost_after`` measurements below and it re-acquires, once the amplitude is steady
  again (a change of material rings for up to 7 ms): when the amplitude fell (the tip
  left the branch) it jumps to the floor and climbs; else it climbs on from where it
  is, stopping at a known frequency whose r is back.

Every step it takes is one grid step (its transient integrated, docs/simulator.md) but
the jump to the floor, where a single orbit makes the landing certain. The node makes
no Zenoh call: :meth:`HoldNode.take_request` gives the drive frequency to ask for, and
its service sends the query and hands the reply back with :meth:`HoldNode.answered`.
"""

from __future__ import annotations

import math
from typing import Annotated, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from afm_core import keys
from afm_core import messages as m
from afm_core.model.flags import HARMONICS, MODES, FlagSet, Probe, period_features
from afm_core.model.shipped import default_manifest
from afm_core.node import Node, Output
from afm_core.pipeline import HOLD, Stage

#: the harmonic each mode's internal resonance puts in u (6:1 and 17:1)
MODE_HARMONIC = dict(zip(MODES, HARMONICS, strict=True))


class HoldConfig(BaseModel):
    """How the controller measures and decides."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Annotated[Literal[2, 3], Field(description="The mode to keep active")] = 2
    settle_periods: Annotated[
        int, Field(description="Periods skipped after a frequency change", ge=0)
    ] = 60
    measure_periods: Annotated[
        int, Field(description="Periods averaged into one measurement", ge=1)
    ] = 60
    lost_after: Annotated[
        int, Field(description="Measurements below lost_fraction before re-acquiring", ge=1)
    ] = 2
    lost_fraction: Annotated[
        float,
        Field(description="Held while r stays above this fraction of r where it began", gt=0, lt=1),
    ] = 0.5
    past_peak: Annotated[
        int, Field(description="Climbing: measurements below the best r that end it", ge=1)
    ] = 2
    peak_gain: Annotated[
        float,
        Field(
            description="Climbing: a peak counts only where r is this many times the lowest "
            "r of the climb (below, r is the noise floor's: 17th harmonics of a few pm)",
            gt=1,
        ),
    ] = 3.0
    margin_steps: Annotated[
        int, Field(description="Grid steps below a branch's end it holds at", ge=0)
    ] = 2
    fall_fraction: Annotated[
        float,
        Field(
            description="A step whose amplitude falls below this fraction of the last one's "
            "has left the branch",
            gt=0,
            lt=1,
        ),
    ] = 0.6
    jump_fraction: Annotated[
        float,
        Field(
            description="Climbing: an amplitude change of more than this fraction between "
            "two steps (a grid step changes it by 1-2 %%) is the material changing, and "
            "the search for r's peak begins again from there",
            gt=0,
        ),
    ] = 0.06
    steady_fraction: Annotated[
        float,
        Field(
            description="Lost: the amplitude is judged once it changes less than this "
            "fraction between two measurements (the change's transient has rung out)",
            gt=0,
        ),
    ] = 0.03
    floor_hz: Annotated[
        float | None,
        Field(description="Where a climb starts, Hz (null: the range's lowest)", gt=0),
    ] = None
    known: Annotated[int, Field(description="Held frequencies remembered", ge=0, le=16)] = 4


class Measurement(BaseModel):
    """One measurement at one drive frequency."""

    model_config = ConfigDict(frozen=True)

    drive_hz: float
    ratio: float  # |U_n| / |U_1|, the mode's harmonic over the fundamental
    probability: float  # the calibrated harmonic probe's
    amplitude_nm: float
    periods: int


def harmonic_probe(mode: int, manifest: dict | None = None) -> Probe:
    """The calibrated ``harmonic`` probe of ``mode`` from a manifest (the shipped one by
    default); ValueError when it has none."""
    manifest = manifest if manifest is not None else default_manifest()
    if manifest is None or "flags" not in manifest:
        raise ValueError("no model manifest with calibrated flags: the detector needs one")
    flags = FlagSet.from_dict(manifest["flags"])
    try:
        return flags.probes[mode]["harmonic"]
    except KeyError:
        raise ValueError(f"the manifest has no harmonic probe of mode {mode}") from None


class HoldNode(Node):
    """The controller (see the module)."""

    STAGE: ClassVar[Stage] = HOLD
    CONFIG: ClassVar[type[BaseModel]] = HoldConfig

    def __init__(self, config: HoldConfig, probe: Probe | None = None, on_reject=None) -> None:
        super().__init__(on_reject)
        self.config = config
        self.probe = probe if probe is not None else harmonic_probe(config.mode)
        self.doing = "reading"  # until the drive's range is known
        self.grid_hz = 0.0
        self.range_hz = (0.0, 0.0)
        self.drive_hz = 0.0  # what plays (or will from applies_at)
        self.applies_at = 0
        self.asked: float | None = None  # a request not answered yet
        self.want: float | None = math.nan  # nan: a read of the drive is due
        self._feats: list[np.ndarray] = []
        self._ratio: list[np.ndarray] = []
        self._amps: list[np.ndarray] = []
        self._skip_to = 0.0  # first sample a measurement may use
        self.last: Measurement | None = None
        #: (hz, r, amplitude) where it held, most recent first
        self.known: list[tuple[float, float, float]] = []
        self._climb: list[Measurement] = []
        self._misses = 0
        self._goal: float | None = None  # where a walk goes (measuring on the way)
        self._hold_at: Measurement | None = None
        self._prev: Measurement | None = None  # the last measurement while lost

    # --- the drive -----------------------------------------------------------------
    def take_request(self) -> float | None:
        """The drive frequency to ask for now (nan: read the drive), or None."""
        if self.asked is not None or self.want is None:
            return None
        self.asked, self.want = self.want, None
        return self.asked

    def answered(self, reply: m.DriveReply | None) -> None:
        """The drive queryable's reply to the request taken (None: no reply came)."""
        asked, self.asked = self.asked, None
        if reply is None or not reply.ok:
            self.counters["drive_refused" if reply is not None else "drive_unanswered"] += 1
            self.want = asked  # ask again
            return
        if reply.range_hz:
            self.range_hz = (reply.range_hz[0], reply.range_hz[-1])
        self.grid_hz = reply.grid_hz
        self.drive_hz, self.applies_at = reply.drive_hz, reply.applies_at_sample
        self._reset_measure()
        if (asked is not None and math.isnan(asked)) or self.doing == "reading":
            self._climb_from_floor()  # a read, or a new run began while it was asked
        else:
            self.counters["drive_set"] += 1

    def _ask(self, hz: float) -> None:
        lo, hi = self.range_hz
        self.want = min(max(hz, lo), hi)

    def _near(self, a: float, b: float) -> bool:
        return abs(a - b) < 0.5 * max(self.grid_hz, 1e-9)

    @property
    def floor_hz(self) -> float:
        return self.config.floor_hz if self.config.floor_hz is not None else self.range_hz[0]

    def _at_top(self) -> bool:
        return self.drive_hz + 0.5 * self.grid_hz > self.range_hz[1]

    # --- measuring -------------------------------------------------------------------
    def _reset_measure(self) -> None:
        self._feats, self._ratio, self._amps = [], [], []
        self._skip_to = -1.0  # set from the first period at the new frequency

    def take(self, name: str, payload: bytes, now_ns: int) -> list[Output]:
        if name != keys.PERIODS:
            return []
        try:
            d = m.decode(payload, expect=m.PeriodScalars)
        except m.MessageError as exc:
            return self.reject(exc.reason, str(exc))
        before = self.runs.run
        if not self.runs.admit(d.msg.run_id, d.msg.seq):
            return self.reject("other_run", f"periods of run {d.msg.run_id!r}")
        self._run = self.runs.run
        if before is not None and self.runs.run != before:  # a new run: read the drive again
            self.counters["runs"] += 1
            self.doing, self._goal, self._climb = "reading", None, []
            self.known, self._hold_at = [], None  # perhaps another sample
            if self.asked is None:
                self.want = math.nan
        if self.asked is not None or self.want is not None or self.doing == "reading":
            return []
        a = d.arrays
        orders = list(d.msg.harmonic_orders)
        try:
            feats = period_features(a, orders)
            j1, jn = orders.index(1), orders.index(MODE_HARMONIC[self.config.mode])
        except ValueError as exc:
            return self.reject("no_harmonics", str(exc))
        start = a["start_sample"]
        finite = np.isfinite(start) & np.isfinite(a["amplitude_nm"]) & np.isfinite(feats).all(1)
        if not finite.all():  # a forged or broken frame: what it says is not measured
            self.reject("not_finite", f"{int((~finite).sum())} of {finite.size} periods")
        at = finite & (
            np.abs(a["drive_frequency_hz"] - self.drive_hz) < 1e-3 * max(self.grid_hz, 1.0)
        )
        at &= start >= self.applies_at
        if d.msg.n_periods == 0 or not at.any():
            return []
        if self._skip_to < 0:
            spp = min(d.msg.sample_rate_hz / self.drive_hz, 1e7)  # samples a period
            self._skip_to = float(start[at][0]) + self.config.settle_periods * spp
        n = sum(len(x) for x in self._amps)
        use = np.flatnonzero(at & (start >= self._skip_to))[: self.config.measure_periods - n]
        if use.size == 0:
            return []
        h = a["harmonics_nm"][use].astype(np.float64)
        self._feats.append(feats[use])
        self._ratio.append(h[:, jn] / np.maximum(h[:, j1], 1e-12))
        self._amps.append(a["amplitude_nm"][use].astype(np.float64))
        if n + use.size >= self.config.measure_periods:
            f = np.concatenate(self._feats).mean(axis=0, keepdims=True)
            meas = Measurement(
                drive_hz=self.drive_hz,
                ratio=float(np.concatenate(self._ratio).mean()),
                probability=float(self.probe.probability({"harmonic": f})[0]),
                amplitude_nm=float(np.concatenate(self._amps).mean()),
                periods=n + use.size,
            )
            self._reset_measure()
            self._skip_to = 0.0  # measure on (a new frequency resets it)
            self.counters["measurements"] += 1
            self.last = meas
            self._decide(meas)
        return []

    # --- deciding ----------------------------------------------------------------------
    def _climb_from_floor(self) -> None:
        self.doing = "climb"
        self._climb = []
        self._goal = None
        self.counters["climbs_from_floor"] += 1
        self._ask(self.floor_hz)

    def _hold(self, meas: Measurement) -> None:
        self.doing = "hold"
        self._misses = 0
        self._hold_at = meas
        self._goal = None
        self.counters["holds"] += 1
        f = meas.drive_hz
        rest = [k for k in self.known if not self._near(k[0], f)]
        self.known = [(f, meas.ratio, meas.amplitude_nm), *rest][: self.config.known]

    def _known_here(self, meas: Measurement) -> bool:
        """r is back at a frequency where it held before."""
        return any(
            self._near(hz, meas.drive_hz) and meas.ratio >= self.config.lost_fraction * r
            for hz, r, _ in self.known
        )

    def _decide(self, meas: Measurement) -> None:
        c = self.config
        if self.doing == "walk":  # to a goal on the branch, measuring on the way
            if self._goal is not None and not self._near(meas.drive_hz, self._goal):
                prev = self._climb[-1] if self._climb else None
                self._climb.append(meas)
                if prev is not None and meas.amplitude_nm < c.fall_fraction * prev.amplitude_nm:
                    self.counters["falls"] += 1
                    self._climb_from_floor()
                    return
                step = self.grid_hz if self._goal > meas.drive_hz else -self.grid_hz
                self._ask(meas.drive_hz + step)
                return
            self._hold(meas)
            return
        if self.doing == "climb":
            prev = self._climb[-1] if self._climb else None
            self._climb.append(meas)
            if self._known_here(meas):
                self.counters["reacquired_known"] += 1
                self._hold(meas)
                return
            best = max(self._climb, key=lambda x: x.ratio)
            if prev is not None and meas.amplitude_nm < c.fall_fraction * prev.amplitude_nm:
                self.counters["falls"] += 1
                goal = best.drive_hz - c.margin_steps * self.grid_hz
                self._climb_from_floor()
                self._goal = max(goal, self.floor_hz)
                self.doing = "approach"
                return
            if prev is not None and abs(meas.amplitude_nm - prev.amplitude_nm) > (
                c.jump_fraction * prev.amplitude_nm
            ):  # not the step: the sample changed under the tip; its peak lies ahead
                self.counters["climb_restarts"] += 1
                self._climb = [meas]
                self._ask(meas.drive_hz + self.grid_hz)
                return
            below = 0
            for x in reversed(self._climb):
                if x is best:
                    break
                below += 1
            floor = min(x.ratio for x in self._climb)
            if below >= c.past_peak and best.ratio < c.peak_gain * floor:
                below = 0  # a wiggle of the noise floor, not a peak: climb on
            if below >= c.past_peak or self._at_top():
                self.counters["peaks" if below >= c.past_peak else "tops"] += 1
                self.doing, self._goal = "walk", best.drive_hz
                self._climb = [meas]
                if self._near(meas.drive_hz, best.drive_hz):
                    self._hold(meas)
                else:
                    self._ask(meas.drive_hz - self.grid_hz)
                return
            self._ask(meas.drive_hz + self.grid_hz)
            return
        if self.doing == "approach":  # at the floor, on the way up to a goal
            self.doing = "walk"
            self._climb = [meas]
            if self._goal is None or self._near(meas.drive_hz, self._goal):
                self._hold(meas)
                return
            self._ask(meas.drive_hz + self.grid_hz)
            return
        if self.doing == "hold":
            ref = self._hold_at
            assert ref is not None
            if meas.ratio >= c.lost_fraction * ref.ratio:
                self._misses = 0
                self.counters["held_measurements"] += 1
                return
            self._misses += 1
            if self._misses < c.lost_after:
                return
            self.counters["lost"] += 1
            self.doing, self._prev = "steady", meas
            return
        if self.doing == "steady":  # lost: wait for the ring to end before judging
            ref, prev = self._hold_at, self._prev
            assert ref is not None and prev is not None
            self._prev = meas
            if meas.ratio >= c.lost_fraction * ref.ratio:
                self.counters["regained"] += 1
                self._hold(meas)
                return
            if abs(meas.amplitude_nm - prev.amplitude_nm) > c.steady_fraction * meas.amplitude_nm:
                return
            if meas.amplitude_nm < c.fall_fraction * ref.amplitude_nm or self._at_top():
                self.counters["lost_branch"] += 1
                self._climb_from_floor()
                return
            self.doing = "climb"
            self._climb = [meas]
            self.counters["climbs_on_branch"] += 1
            self._ask(meas.drive_hz + self.grid_hz)

    # --- reporting -----------------------------------------------------------------
    def gauges(self) -> dict[str, float]:
        out = {"drive_hz": self.drive_hz, "grid_hz": self.grid_hz}
        if self.last is not None:
            out["ratio"] = self.last.ratio
            out["probability"] = self.last.probability
            out["amplitude_nm"] = self.last.amplitude_nm
        for i, (hz, _, _) in enumerate(self.known):
            out[f"known_{i}_hz"] = hz
        return out

    def state(self) -> str:
        return f"{self.doing} at {self.drive_hz / 1e3:.3f} kHz (mode {self.config.mode})"
