"""``afm bench hold``: the closed loop on a two-material sample, with the controller and
with a fixed drive frequency, on the sample clock.

The emulated FPGA scanning the sample, the featurizer and the hold controller run as
their nodes in one process (:func:`closed_loop`): each chunk's periods go to the
controller, and what it asks for is answered at once and plays from the next chunk (the
drive queryable's semantics), so the loop's latency is one chunk (1.05 ms) plus
``latency_chunks`` more: what the bench measures is the controller, not this machine's
scheduling. Two frames are scanned; the first is the warm-up (the controller's search,
the fixed drive's approach from below) and the second is scored against the truth.

Measured (JSON; the key names are kept so that runs compare over time):

- ``fraction_pixels_mode_active_hold`` / ``_open``: pixels whose truth has the mode
  active for at least half their time, with the controller / at the fixed frequency that
  is best for the first material (the middle of its band, reached from below);
- ``fraction_pixels_mode_active_best_fixed``: the best any single frequency does over
  the whole sample (a dry run of the landing table at every grid frequency): the control
  the controller must beat;
- ``reacquire_after_boundary_ms``: p50 / p95 over the boundaries the tip crosses in the
  scored frame, from the first sample on the new material to the first with the mode
  active again (0 when it stays active); ``not_reacquired``: boundaries after which it
  was not active before the next;
- ``map_contrast``: how well the 6th-harmonic map's pixels tell the two materials apart,
  with and without the controller: max(AUC, 1 - AUC) of the pixel values against the
  material map (``map_contrast_*.h6_auc`` is the AUC itself, above 0.5 where the second
  material reads higher).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from afm_core import keys
from afm_core import messages as m
from afm_core.about import software_version
from afm_core.features.node import FeaturizerNode
from afm_core.hold import MODE_HARMONIC, HoldConfig, HoldNode
from afm_core.sim import scan as sc
from afm_core.sim.fpga import AdcConfig, transient_tolerance_nm
from afm_core.sim.params import SimParams, preset
from afm_core.sim.scanner import ScanEmulator
from afm_core.sim.sweep import sweep_omegas
from services.bench import machine

#: the bench's grid: the sample's default, below both materials' hysteresis to above the
#: soft one's band
GRID_HZ = sc.SampleSpec().grid_hz


@dataclass
class ScanRun:
    """What one closed-loop scan produced."""

    spec: sc.SampleSpec
    fs: float
    truths: list[m.Truth]
    periods: dict[str, np.ndarray]
    orders: list[int]
    counters: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0


def scan_work_of(grid: tuple[float, float, float] = GRID_HZ, materials: int = 2) -> int:
    """The progress units :func:`scan_table` counts for ``grid``."""
    f0 = preset("dataset1").f0_hz
    return sc.scan_work(len(sweep_omegas(grid[0] / f0, grid[1] / f0, grid[2] / f0)), materials)


def scan_table(
    params: SimParams | None = None,
    spec: sc.SampleSpec | None = None,
    adc: AdcConfig | None = None,
    grid: tuple[float, float, float] = GRID_HZ,
    progress=None,
) -> sc.ScanTable:
    params = params or preset("dataset1")
    spec = spec or sc.SampleSpec()
    adc = adc or AdcConfig()
    f0 = params.f0_hz
    om = sweep_omegas(grid[0] / f0, grid[1] / f0, grid[2] / f0)
    return sc.build_scan(
        params, om, spec, transient_tolerance_nm(adc), adc.orbit_points, progress, workers=2
    )


def closed_loop(
    table: sc.ScanTable,
    adc: AdcConfig,
    spec: sc.SampleSpec,
    hold: HoldNode | None = None,
    fixed_hz: float | None = None,
    latency_chunks: int = 0,
    seed: int = 0,
) -> ScanRun:
    """Scan ``spec`` with ``hold`` closing the loop, or with the drive stepped up from the
    grid's floor to ``fixed_hz`` one grid step a chunk and left there."""
    emu = ScanEmulator(table, adc, spec, "bench", "bench", seed)
    feat = FeaturizerNode()
    start = m.RunStart.make(
        instrument="bench",
        run_id="bench",
        seq=0,
        t_ns=0,
        software_version=software_version(),
        sample_rate_hz=adc.sample_rate_hz,
        chunk_samples=adc.chunk_samples,
        config={"scan": True, "sample": spec.model_dump(mode="json")},
    )
    feat.process(keys.RUN_START, m.encode(start), 0)
    if hold is not None:
        hold.process(keys.RUN_START, m.encode(start), 0)
    ramp: list[float] = []
    if fixed_hz is not None:
        lo = emu.range_hz[0]
        n = max(0, round((fixed_hz - lo) / emu.grid_hz))
        ramp = [lo + k * emu.grid_hz for k in range(n + 1)]
    queue: list[tuple[int, float]] = []  # (chunk it is answered at, hz)
    truths: list[m.Truth] = []
    parts: dict[str, list[np.ndarray]] = {}
    orders: list[int] = []
    t0 = time.perf_counter()
    while not emu.done:
        if hold is not None:
            req = hold.take_request()
            if req is not None:
                queue.append((emu.chunk + latency_chunks, req))
            while queue and queue[0][0] <= emu.chunk:
                _, hz = queue.pop(0)
                hold.answered(emu.drive(None if np.isnan(hz) else m.DriveRequest(drive_hz=hz)))
        elif ramp:
            emu.set_drive(ramp.pop(0))
        tns = int(emu.sample / adc.sample_rate_hz * 1e9)
        for name, msg, payload in emu.frames(tns):
            if name == keys.TRUTH:
                truths.append(msg)
                continue
            for oname, omsg, arrays in feat.process(keys.RAW, payload, tns):
                if oname != keys.PERIODS:
                    continue
                orders = list(omsg.harmonic_orders)
                for k in ("start_sample", "amplitude_nm", "harmonics_nm", "drive_frequency_hz"):
                    parts.setdefault(k, []).append(arrays[k])
                if hold is not None:
                    hold.process(keys.PERIODS, m.encode(omsg, arrays), tns)
    periods = {k: np.concatenate(v) for k, v in parts.items()}
    counters = dict(hold.counters) if hold is not None else {}
    counters["drive_jumps"] = emu.jumps
    seconds = time.perf_counter() - t0
    return ScanRun(spec, adc.sample_rate_hz, truths, periods, orders, counters, seconds)


@dataclass
class PixelTruth:
    """Per pixel of one frame, in raster order."""

    first: np.ndarray  # int64[P]: first sample
    end: np.ndarray  # int64[P]
    material: np.ndarray  # int[P]
    xy: np.ndarray  # int[P, 2]
    active_fraction: np.ndarray  # float[P]: of its samples with the mode active


def pixel_truth(run: ScanRun, mode: int, frame: int) -> PixelTruth:
    """The truth of every pixel of frame ``frame`` (0 the first)."""
    t = run.truths
    first = np.array([x.first_sample for x in t], dtype=np.int64)
    end = np.append(first[1:], first[-1] + t[-1].n_samples)
    act = np.array([getattr(x, f"mode{mode}_active") for x in t])
    starts = [i for i, x in enumerate(t) if x.cause == "pixel"]
    size = int(np.prod(run.spec.pixels))
    starts = starts[frame * size : (frame + 1) * size]
    names = [mt.name for mt in run.spec.materials]
    out_first, out_end, mat, xy, frac = [], [], [], [], []
    for j, i in enumerate(starts):
        stop = starts[j + 1] if j + 1 < len(starts) else len(t)
        a, b = first[i], end[stop - 1]
        dur = end[i:stop] - first[i:stop]
        out_first.append(a), out_end.append(b)
        mat.append(names.index(t[i].material)), xy.append((t[i].pixel_x, t[i].pixel_y))
        frac.append(float((dur * act[i:stop]).sum() / max(1, dur.sum())))
    return PixelTruth(
        np.array(out_first), np.array(out_end), np.array(mat), np.array(xy), np.array(frac)
    )


def reacquire_ms(run: ScanRun, mode: int, px: PixelTruth) -> tuple[list[float], int]:
    """(ms from each boundary the tip crosses to the mode active again, the boundaries
    after which it was not before the next)."""
    t = run.truths
    first = np.array([x.first_sample for x in t], dtype=np.int64)
    act = np.array([getattr(x, f"mode{mode}_active") for x in t])
    times, missed = [], 0
    bounds = [k for k in range(1, len(px.material)) if px.material[k] != px.material[k - 1]]
    for j, k in enumerate(bounds):
        a = px.first[k]
        b = px.first[bounds[j + 1]] if j + 1 < len(bounds) else px.end[-1]
        # the state in force at a, then every state that begins before b
        i0 = int(np.searchsorted(first, a, side="right")) - 1
        hit = [max(first[i], a) for i in range(i0, len(t)) if first[i] < b and act[i]]
        if hit:
            times.append(1e3 * (hit[0] - a) / run.fs)
        else:
            missed += 1
    return times, missed


def pixel_means(run: ScanRun, px: PixelTruth, order: int) -> np.ndarray:
    """float[P]: the mean amplitude of harmonic ``order`` of the periods in each pixel."""
    j = run.orders.index(order)
    s = run.periods["start_sample"]
    h = run.periods["harmonics_nm"][:, j]
    out = np.full(len(px.first), np.nan)
    for k, (a, b) in enumerate(zip(px.first, px.end, strict=True)):
        sel = (s >= a) & (s < b)
        if sel.any():
            out[k] = float(h[sel].mean())
    return out


def dry_fraction(table: sc.ScanTable, spec: sc.SampleSpec, grid: int, mode: int) -> float:
    """The fraction of a frame's pixels whose orbit has the mode active at a fixed grid
    frequency reached from the floor on the first pixel's material: the landing table
    walked pixel by pixel (a frame before it, as the scored frame has)."""
    mats = sc.material_map(spec)
    x, y = sc.raster(spec, 0)
    node = table.start_node(int(mats[y, x]), 0)
    for _ in range(grid):
        node = int(table.landing[node, 1])
    size = mats.size
    hits = 0
    for p in range(2 * size):
        x, y = sc.raster(spec, p)
        node = int(table.landing[node, 2 + int(mats[y, x])])
        hits += p >= size and bool(table.active[node, mode - 2])
    return hits / size


def first_material_frequency(table: sc.ScanTable, mode: int) -> int:
    """The grid frequency best for the first material alone: the middle of the longest
    run of frequencies where its forward-swept orbit (the branch a climb from below
    follows) has the mode active."""
    # the forward sweep's orbit at grid i is its step i: a node of its own at every i
    fwd = np.flatnonzero((table.material == 0) & (table.step == table.grid))
    sweep_active = table.active[fwd[np.argsort(table.grid[fwd])], mode - 2]
    best, run, start, best_start = 0, 0, 0, 0
    for i, a in enumerate(sweep_active):
        run = run + 1 if a else 0
        if run == 1:
            start = i
        if run > best:
            best, best_start = run, start
    if best == 0:
        raise ValueError(f"the first material has no band of mode {mode} on this grid")
    return best_start + (best - 1) // 2


def emulator_cost(table: sc.ScanTable, adc: AdcConfig, spec: sc.SampleSpec, n: int = 64) -> dict:
    """The scanning emulator's time a chunk on this thread, on the first material, the
    drive stepped every other chunk up and down 16 grid steps (every step rings),
    against the 1.05 ms a chunk lasts at 250 MS/s; two passes over the same steps (a
    ring the emulator did not read at the ADC's samples when it was made is read the
    first time it plays, once), and the construction (which reads the climbs' rings)."""
    one = spec.model_copy(
        update={"frames": 0, "pattern": "image", "image": ["0"], "pixels": (1, 1)}
    )
    t0 = time.perf_counter()
    emu = ScanEmulator(table, adc, one, "bench", "b", 0)  # one material: the steps alone
    built = time.perf_counter() - t0
    emu.frames(0)
    lo, step = emu.range_hz[0], emu.grid_hz
    walk = [lo + step * (k if k <= 16 else 32 - k) for k in range(32)]
    out: dict = {}
    for name in ("first_pass", "second_pass"):
        t = time.perf_counter()
        for k in range(n):
            if k % 2 == 0:
                emu.set_drive(walk[(k // 2) % len(walk)])
            emu.frames(0)
        per = (time.perf_counter() - t) / n
        out[f"ms_per_chunk_{name}"] = round(1e3 * per, 3)
        out[f"ratio_to_realtime_{name}"] = round(adc.chunk_samples / adc.sample_rate_hz / per, 2)
    out["drive_steps_a_pass"] = n // 2
    out["construction_s"] = round(built, 2)
    out["rings_read_at_construction_mib"] = round(
        sum(r.nbytes for r in emu._cache.values()) / 2**20, 1
    )
    return out


def _auc(values: np.ndarray, labels: np.ndarray) -> float:
    from replay.maps import map_auc

    return map_auc(values, labels)


def bench_hold(
    mode: int = 2,
    pixels: tuple[int, int] = (16, 4),
    pixel_s: float = 4e-3,
    snr_db: float = 40.0,
    pattern: str = "halves",
    latency_chunks: int = 0,
    seed: int = 0,
    progress=None,
    figure_path: str | None = None,
) -> dict:
    """The two scans and the control (see the module); 40 dB SNR is 1 % noise;
    ``figure_path``: also draw :func:`figure` there."""
    spec = sc.SampleSpec(pixels=pixels, pixel_s=pixel_s, frames=2, pattern=pattern)
    adc = AdcConfig(snr_db=snr_db, seed=seed)
    t0 = time.perf_counter()
    table = scan_table(spec=spec, adc=adc, progress=progress)
    build_s = time.perf_counter() - t0
    f0 = table.f0_hz
    open_grid = first_material_frequency(table, mode)
    open_hz = float(table.omega[open_grid] * f0)
    dry = [dry_fraction(table, spec, g, mode) for g in range(table.omega.shape[0])]
    best_grid = int(np.argmax(dry))
    runs = {
        "hold": closed_loop(
            table, adc, spec, HoldNode(HoldConfig(mode=mode)), None, latency_chunks, seed
        ),
        "open": closed_loop(table, adc, spec, None, open_hz, 0, seed),
    }
    out: dict = {
        "benchmark": "hold",
        "emulator": emulator_cost(table, adc, spec),
        "machine": machine(),
        "mode": mode,
        "sample": {
            "materials": [mt.model_dump() for mt in spec.materials],
            "pattern": pattern,
            "pixels": list(pixels),
            "pixel_ms": round(1e3 * pixel_s, 3),
            "noise_percent": round(100 * 10 ** (-snr_db / 20), 2),
        },
        "scan_table": {**table.summary(), "build_s": round(build_s, 1)},
        "loop_latency_chunks": 1 + latency_chunks,
        "open_drive_hz": round(open_hz, 1),
        "best_fixed_drive_hz": round(float(table.omega[best_grid] * f0), 1),
        "fraction_pixels_mode_active_best_fixed": round(dry[best_grid], 3),
        "fraction_pixels_mode_active_open_dry": round(dry[open_grid], 3),
    }
    for name, run in runs.items():
        px = pixel_truth(run, mode, frame=1)
        times, missed = reacquire_ms(run, mode, px)
        h6 = pixel_means(run, px, 6)
        out[f"fraction_pixels_mode_active_{name}"] = round(
            float(np.mean(px.active_fraction >= 0.5)), 3
        )
        out[f"mode_active_time_fraction_{name}"] = round(float(px.active_fraction.mean()), 3)
        q = [round(float(v), 2) for v in np.percentile(times, [50, 95])] if times else [None] * 2
        out[f"reacquire_after_boundary_ms_{name}"] = {
            "p50": q[0],
            "p95": q[1],
            "boundaries": len(times) + missed,
            "not_reacquired": missed,
        }
        auc = _auc(h6, px.material)
        out[f"map_contrast_{name}"] = {
            "h6_auc": None if np.isnan(auc) else round(auc, 3),
            # how well the map tells the materials apart, whichever reads higher
            "h6_separation": None if np.isnan(auc) else round(max(auc, 1 - auc), 3),
        }
        out[f"counters_{name}"] = run.counters
        out[f"loop_s_{name}"] = round(run.seconds, 1)
    out["reacquire_after_boundary_ms"] = out["reacquire_after_boundary_ms_hold"]
    out["map_contrast"] = {
        "hold": out["map_contrast_hold"]["h6_separation"],
        "open": out["map_contrast_open"]["h6_separation"],
    }
    if figure_path:
        out["figure"] = figure(table, runs, mode, figure_path)
    h, o = out["fraction_pixels_mode_active_hold"], out["fraction_pixels_mode_active_open"]
    out["targets"] = {
        "fraction_hold_at_least_0.9": h >= 0.9,
        "hold_at_least_open_plus_0.3": h >= o + 0.3,
    }
    return out


def figure(table: sc.ScanTable, runs: dict[str, ScanRun], mode: int, path: str) -> str:
    """The bench's figure: (top) every material's orbits over the grid, the mode's
    harmonic over the fundamental on each branch, filled where the truth has the mode
    active; (bottom) the drive frequency over the scored frame with the controller and
    fixed, the material under the tip shaded and the truth's activity marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = MODE_HARMONIC[mode]
    f = table.omega[table.grid] * table.f0_hz / 1e3
    spec = np.fft.rfft(table.orbit_nm.astype(np.float64), axis=1)
    r = np.abs(spec[:, n]) / np.abs(spec[:, 1])
    amp = np.ptp(table.orbit_nm, axis=1) / 2
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(9, 7.5), constrained_layout=True)
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red")
    G = table.omega.shape[0]
    for mi, mt in enumerate(table.materials):
        c = colours[mi % len(colours)]
        cells = [table.nodes_at(mi, g) for g in range(G)]
        upper = np.array([cs[np.argmax(amp[cs])] for cs in cells])
        lower = np.array([cs[np.argmin(amp[cs])] for cs in cells])
        for label, k, style in (("upper", upper, "-"), ("lower", lower, ":")):
            a0.semilogy(f[k], r[k], style, color=c, label=f"{mt.name}, {label} branch")
            act = k[table.active[k, mode - 2]]
            a0.semilogy(f[act], r[act], "o", color=c, ms=5)
    a0.set_xlabel("drive frequency, kHz")
    a0.set_ylabel(f"|U{n}| / |U1|")
    a0.set_title(f"orbits of the sample (dots: mode {mode} active by the truth)")
    a0.legend(fontsize=8)
    for name, run in runs.items():
        t = run.truths
        size = int(np.prod(run.spec.pixels))
        starts = [i for i, x in enumerate(t) if x.cause == "pixel"]
        first = starts[size] if len(starts) > size else 0
        xs = np.array([x.first_sample for x in t[first:]]) / run.fs * 1e3
        ys = np.array([x.drive_frequency_hz for x in t[first:]]) / 1e3
        act = np.array([getattr(x, f"mode{mode}_active") for x in t[first:]])
        style = "-" if name == "hold" else "--"
        a1.step(xs, ys, style, where="post", label=f"{name}: drive", lw=1.2)
        a1.plot(xs[act], ys[act], ".", ms=4, label=f"{name}: mode {mode} active")
        if name == "hold":
            names = [m_.name for m_ in run.spec.materials]
            for x in t[first:]:
                if x.cause == "pixel" and names.index(x.material) == 1:
                    a = x.first_sample / run.fs * 1e3
                    a1.axvspan(a, a + x.n_samples / run.fs * 1e3, color="0.9", lw=0)
    a1.set_xlabel("time since the run began, ms: the scored frame (grey: the second material)")
    a1.set_ylabel("drive frequency, kHz")
    a1.legend(fontsize=8, loc="lower right")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
