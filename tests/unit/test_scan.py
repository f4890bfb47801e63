"""A scanned sample: the material map and raster, the scan table (orbits, landings,
transients) and the emulator that plays it while the drive frequency is set freely."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from afm_core import keys
from afm_core import messages as m
from afm_core.sim import scan as sc
from afm_core.sim.fpga import AdcConfig, transient_tolerance_nm
from afm_core.sim.params import preset
from afm_core.sim.scanner import ScanEmulator, chunks_per_pixel
from afm_core.sim.sweep import sweep_omegas

STIFF, SOFT = sc.DEFAULT_MATERIALS
#: the emulator tests' grid: below the stiff material's hysteresis to above its band
GRID_HZ = (165_000.0, 176_600.0, 664.0)
FS = 250e6
#: the emulator's own bound on the rings it reads at the ADC's samples
CACHE_BYTES = ScanEmulator.CACHE_BYTES


@pytest.fixture(autouse=True, scope="module")
def _small_ring_cache():
    """Each emulator reads ahead only 16 MiB of rings (not 192: 0.05 s a construction,
    not 0.5-1.5 s); the rest are read when they play, and the cache evicts. One test
    compares this with the full read-ahead."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ScanEmulator, "CACHE_BYTES", 16 << 20)
        yield


@pytest.fixture(scope="module")
def table() -> sc.ScanTable:
    """Both default materials over an 18-point grid (about 7 s on two cores)."""
    params = preset("dataset1")
    f0 = params.f0_hz
    lo, hi, step = GRID_HZ
    om = sweep_omegas(lo / f0, hi / f0, step / f0)
    spec = sc.SampleSpec(materials=[STIFF, SOFT])
    return sc.build_scan(params, om, spec, transient_tolerance_nm(AdcConfig()), workers=2)


def freqs(t: sc.ScanTable) -> np.ndarray:
    return t.omega * t.f0_hz


def ptp(t: sc.ScanTable, k: int) -> float:
    return float(np.ptp(t.orbit_nm[k]))


def tapping(t: sc.ScanTable, material: int, grid: int) -> int:
    """The node of the largest orbit at (material, grid)."""
    c = t.nodes_at(material, grid)
    return int(c[np.argmax([ptp(t, k) for k in c])])


def low(t: sc.ScanTable, material: int, grid: int) -> int:
    c = t.nodes_at(material, grid)
    return int(c[np.argmin([ptp(t, k) for k in c])])


def two_orbits(t: sc.ScanTable, material: int) -> list[int]:
    """Grid indices where ``material`` has two orbits (its hysteresis)."""
    return [g for g in range(t.omega.shape[0]) if t.nodes_at(material, g).size == 2]


def pixel_s(chunks: int, chunk_samples: int = 262144) -> float:
    """A dwell that rounds up to exactly ``chunks`` chunks."""
    return (chunks - 0.5) * chunk_samples / FS


def one_pixel(chunks: int, **kw) -> sc.SampleSpec:
    """A homogeneous stiff sample of one pixel: the drive changes, the material never."""
    return sc.SampleSpec(
        materials=[STIFF], pattern="image", image=["0"], pixels=(1, 1), frames=1, **kw
    )


def chunk(emu: ScanEmulator) -> tuple[list[m.Truth], m.RawChunk, np.ndarray]:
    """The next chunk: its truths, its RawChunk, its samples (int32)."""
    out = emu.step(0)
    truths = [msg for name, msg, _ in out if name == keys.TRUTH]
    (raw,) = [(msg, a) for name, msg, a in out if name == keys.RAW]
    return truths, raw[0], raw[1]["samples"].astype(np.int32)


def steady_counts(emu: ScanEmulator, at: int, n: int) -> np.ndarray:
    """What ``n`` noiseless samples of the node playing now are from buffer position
    ``at``: its buffer, clipped and rounded as the ADC kernel does (in float32)."""
    sig = emu._signals[emu.node]
    c = sig.counts[(at + np.arange(n)) % sig.L]
    lo, hi = emu.adc_side._clip
    v = np.minimum(np.maximum(c + np.float32(0), lo), hi)
    return (v + (np.float32(0.5) - lo)).astype(np.int32) + np.int32(lo)


def max_step(*parts: np.ndarray) -> int:
    return int(np.abs(np.diff(np.concatenate(parts))).max())


# --- the map and the raster ----------------------------------------------------------


def test_halves_put_material_0_left_and_1_right() -> None:
    spec = sc.SampleSpec(pattern="halves", pixels=(4, 2))
    mp = sc.material_map(spec)
    assert mp.dtype == np.int8 and mp.shape == (2, 4) and mp.flags.c_contiguous
    np.testing.assert_array_equal(mp, [[0, 0, 1, 1], [0, 0, 1, 1]])


def test_stripes_alternate_vertically() -> None:
    spec = sc.SampleSpec(pattern="stripes", stripes=4, pixels=(8, 3))
    np.testing.assert_array_equal(sc.material_map(spec), [[0, 0, 1, 1, 0, 0, 1, 1]] * 3)


def test_disc_is_material_1_in_a_centred_disc() -> None:
    spec = sc.SampleSpec(pattern="disc", pixels=(5, 5))
    inner = [0, 1, 1, 1, 0]
    np.testing.assert_array_equal(sc.material_map(spec), [[0] * 5, inner, inner, inner, [0] * 5])


def test_image_pattern_is_parsed_a_digit_a_pixel() -> None:
    mats = [STIFF, SOFT, sc.Material(name="third", modulus_gpa=5.0)]
    spec = sc.SampleSpec(materials=mats, pattern="image", image=["012", "210"], pixels=(3, 2))
    np.testing.assert_array_equal(sc.material_map(spec), [[0, 1, 2], [2, 1, 0]])


@pytest.mark.parametrize(
    ("image", "pixels", "words"),
    [
        (["01", "10", "01"], (2, 2), "2 lines of 2 digits"),  # a line too many
        (["01", "1"], (2, 2), "2 lines of 2 digits"),  # a line too short
        (["0a", "10"], (2, 2), "digits only"),
        (["0-", "10"], (2, 2), "digits only"),
        (["02", "10"], (2, 2), "material 2; 2 are given"),
    ],
)
def test_an_image_that_does_not_fit_is_refused_by_name(image, pixels, words) -> None:
    with pytest.raises(ValueError, match=words):
        sc.SampleSpec(pattern="image", image=image, pixels=pixels)


def test_an_image_with_a_superscript_digit_is_refused_as_not_a_digit() -> None:
    with pytest.raises(ValueError, match="digits only"):
        sc.SampleSpec(pattern="image", image=["0\u00b2", "10"], pixels=(2, 2))


@pytest.mark.parametrize("pixels", [(4, 3), (5, 2), (1, 4), (3, 1), (1, 1)])
def test_raster_is_a_serpentine_covering_every_pixel_once_a_frame(pixels) -> None:
    nx, ny = pixels
    spec = sc.SampleSpec(pixels=pixels, materials=[STIFF, SOFT])
    path = [sc.raster(spec, i) for i in range(nx * ny)]
    assert sorted(path) == [(x, y) for x in range(nx) for y in range(ny)]
    for (x0, y0), (x1, y1) in itertools.pairwise(path):
        assert abs(x1 - x0) + abs(y1 - y0) == 1, (x0, y0, x1, y1)
    # even lines left to right, odd lines back; the next frame repeats the path
    assert path[:nx] == [(x, 0) for x in range(nx)]
    if ny > 1:
        assert path[nx : 2 * nx] == [(x, 1) for x in reversed(range(nx))]
    assert [sc.raster(spec, i + nx * ny) for i in range(nx * ny)] == path


# --- the scan table ------------------------------------------------------------------


def test_landing_table_is_consistent(table) -> None:
    """Every landing is a node of the right material and grid point; off the grid -1."""
    t, G = table, table.omega.shape[0]
    K, M = t.n_nodes, len(t.materials)
    assert t.landing.shape == (K, 2 + M)
    for k in range(K):
        mat, g = int(t.material[k]), int(t.grid[k])
        assert t.landing[k, 2 + mat] == k
        for col, dg in ((0, -1), (1, 1)):
            to = int(t.landing[k, col])
            if not 0 <= g + dg < G:
                assert to == -1 and (k, col) not in t.rings
            else:
                assert t.material[to] == mat and t.grid[to] == g + dg
                assert (k, col) in t.rings
        for other in range(M):
            if other != mat:
                to = int(t.landing[k, 2 + other])
                assert t.material[to] == other and t.grid[to] == g
                assert (k, 2 + other) in t.rings
    # at most two orbits a frequency, and start_node is the smaller of them
    for mat in range(M):
        for g in range(G):
            c = t.nodes_at(mat, g)
            assert 1 <= c.size <= 2
            assert t.start_node(mat, g) == low(t, mat, g)


def test_hysteresis_has_two_orbits_and_below_it_one(table) -> None:
    t, f = table, freqs(table)
    stiff = two_orbits(t, 0)
    assert stiff == list(range(stiff[0], stiff[-1] + 1))  # one band
    assert 166e3 < f[stiff[0]] < 168.5e3 and 174e3 < f[stiff[-1]] < 176e3
    assert all(t.nodes_at(0, g).size == 1 for g in range(stiff[0]))
    assert all(t.nodes_at(0, g).size == 1 for g in range(stiff[-1] + 1, f.size))
    soft = two_orbits(t, 1)
    assert soft == list(range(soft[0], f.size))  # to the top of the grid
    assert 166e3 < f[soft[0]] < 168.5e3
    assert all(t.nodes_at(1, g).size == 1 for g in range(soft[0]))
    # the two branches: tapping (~10-12 nm amplitude) and low (a few nm at most)
    g = stiff[len(stiff) // 2]
    assert 18 < ptp(t, tapping(t, 0, g)) < 28 and ptp(t, low(t, 0, g)) < 6


def test_mode_2_is_active_on_the_tapping_branch_in_each_materials_band(table) -> None:
    t, f = table, freqs(table)
    stiff = [k for k in range(t.n_nodes) if t.material[k] == 0 and t.active[k, 0]]
    soft = [k for k in range(t.n_nodes) if t.material[k] == 1 and t.active[k, 0]]
    assert len(stiff) >= 5 and soft
    for mat, nodes, band in ((0, stiff, (168.5e3, 175.5e3)), (1, soft, (174.5e3, 175.7e3))):
        for k in nodes:
            g = int(t.grid[k])
            assert band[0] <= f[g] <= band[1], (mat, f[g])
            assert k == tapping(t, mat, g)  # never the low branch


def test_a_step_up_keeps_the_tapping_branch_while_it_exists(table) -> None:
    t = table
    band = two_orbits(t, 0)
    for g in band[:-1]:
        src = tapping(t, 0, g)
        to = int(t.landing[src, 1])
        assert to == tapping(t, 0, g + 1)
        assert abs(ptp(t, to) - ptp(t, src)) < 0.2 * ptp(t, src)


def test_a_step_past_the_branchs_end_drops_to_the_low_branch(table) -> None:
    t = table
    last = two_orbits(t, 0)[-1]
    src = tapping(t, 0, last)
    to = int(t.landing[src, 1])
    assert ptp(t, to) < ptp(t, src) / 3
    assert t.rings[(src, 1)].periods > 0  # the fall is integrated, not a jump


def test_a_change_of_material_off_the_tapping_branch_end_lands_low(table) -> None:
    """At the stiff branch's last frequency a change of material from either tapping
    orbit lands on the other material's low branch."""
    t = table
    g = two_orbits(t, 0)[-1]
    assert t.landing[tapping(t, 0, g), 3] == low(t, 1, g)
    assert t.landing[tapping(t, 1, g), 2] == low(t, 0, g)


def test_a_change_of_material_out_of_contact_rings_for_no_period(table) -> None:
    """Non-contact orbits do not depend on E*: the low branches are the same orbit."""
    t = table
    for g in two_orbits(t, 0):
        if t.nodes_at(1, g).size < 2:
            continue
        src = low(t, 0, g)
        to = int(t.landing[src, 3])
        assert to == low(t, 1, g)
        np.testing.assert_allclose(t.orbit_nm[to], t.orbit_nm[src], atol=2 * t.tol_nm)
        assert t.rings[(src, 3)].periods == 0


def test_every_ring_is_bounded_and_a_settled_one_ends_near_its_orbit(table) -> None:
    t = table
    assert t.rings
    for key, r in t.rings.items():
        assert 0 <= r.periods <= sc.RING_PERIODS, key
        assert r.samples.dtype == np.int16 and r.samples.size == r.periods * sc.RING_POINTS
        if r.periods and r.settles:
            last = np.abs(r.samples[-sc.RING_POINTS :] * r.scale).max()
            assert last < 10 * t.tol_nm, (key, last)


# --- upsample ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "ring",
    [
        (np.arange(100) * 37 - 1800).astype(np.int16),  # a ramp
        np.rint(3000 * np.sin(2 * np.pi * np.arange(100) / 23.7)).astype(np.int16),
    ],
)
def test_upsample_is_linear_interpolation_until_the_rings_end(ring) -> None:
    start, rate = 2.2345, 0.3719
    out = np.full(400, -7, np.int16)
    n = sc.upsample(ring, start, rate, out)
    x = start + rate * np.arange(out.size)
    assert n == int(np.sum(x < ring.size - 1))  # those before its last point
    assert 0 < n < out.size
    expect = np.interp(x[:n], np.arange(ring.size), ring.astype(float))
    assert np.abs(out[:n] - expect).max() <= 0.5 + 1e-9  # exact within the rounding
    assert (out[n:] == -7).all()  # the rest left as it was


def test_upsample_fills_all_when_the_ring_is_long_enough() -> None:
    ring = np.arange(1000, dtype=np.int16)
    out = np.zeros(50, np.int16)
    assert sc.upsample(ring, 10.0, 2.0, out) == 50
    np.testing.assert_array_equal(out, 10 + 2 * np.arange(50))


# --- the emulator ------------------------------------------------------------------


def test_chunks_per_pixel_rounds_the_dwell_up() -> None:
    adc = AdcConfig()
    assert chunks_per_pixel(adc, sc.SampleSpec(pixel_s=4e-3)) == 4  # 3.81 chunks
    assert chunks_per_pixel(adc, sc.SampleSpec(pixel_s=pixel_s(3))) == 3
    assert chunks_per_pixel(adc, sc.SampleSpec(pixel_s=1e-9)) == 1


def test_a_pixel_truth_begins_every_pixel_in_raster_order(table) -> None:
    adc = AdcConfig(snr_db=None)
    spec = sc.SampleSpec(pixels=(3, 2), pixel_s=pixel_s(2), frames=2)
    emu = ScanEmulator(table, adc, spec, "sim0", "run1")
    mp = sc.material_map(spec)
    n = adc.chunk_samples
    truths: list[m.Truth] = []
    for c in range(2 * 12):
        out = emu.frames(1000 + c)
        assert out[-1][0] == keys.RAW and len(out) in (1, 2)
        raw = out[-1][1]
        assert raw.first_sample == c * n and raw.seq == c
        if c % 2 == 0:  # the pixel's first chunk: its truth first
            name, truth, _ = out[0]
            assert name == keys.TRUTH and truth.cause == "pixel"
            p = c // 2
            x, y = sc.raster(spec, p)
            assert (truth.pixel_x, truth.pixel_y) == (x, y)
            assert truth.material == spec.materials[mp[y, x]].name
            # a change of material lands where the chunk's first drive period begins
            spp = FS / raw.drive_frequency_hz
            assert 0 <= truth.first_sample - raw.first_sample <= spp
            assert truth.first_sample + truth.n_samples == raw.first_sample + 2 * n
            assert truth.repeat == p // 6
            assert truth.drive_frequency_hz == raw.drive_frequency_hz
            truths.append(truth)
        else:
            assert len(out) == 1  # no drive change: no other truth
        assert raw.sweep_step == truths[-1].step
    assert [t.seq for t in truths] == list(range(12))
    assert emu.done
    assert emu.frames(0) == [] and emu.step(0) == []


def test_set_drive_plays_from_the_next_chunk_with_a_drive_truth(table) -> None:
    adc = AdcConfig(snr_db=None)
    spec = one_pixel(4, pixel_s=pixel_s(4))
    emu = ScanEmulator(table, adc, spec, "sim0", "run1")
    f = freqs(table)
    chunk(emu)
    assert emu.grid_hz == pytest.approx(664, rel=1e-6)
    played, at = emu.set_drive(f[1] + 100)  # the nearest grid point plays
    assert at == emu.sample and emu.drive_pending
    assert played == pytest.approx(f[1], abs=2.0) and played == emu.frequency_hz(1)
    truths, raw, _ = chunk(emu)
    assert not emu.drive_pending
    (truth,) = truths
    assert truth.cause == "drive" and truth.first_sample == at
    assert truth.drive_frequency_hz == played and truth.material == "stiff"
    assert truth.n_samples == 3 * adc.chunk_samples  # the rest of the pixel
    assert truth.transient_samples > 0 and truth.settles
    assert raw.first_sample == at and raw.drive_frequency_hz == played
    assert int(table.grid[emu.node]) == 1
    # the drive queryable: same semantics
    req = m.DriveRequest(drive_hz=float(f[2]))
    reply = emu.drive(req)
    assert reply.ok and reply.requested_hz == req.drive_hz and reply.run_id == "run1"
    assert reply.range_hz == [emu.frequency_hz(0), emu.frequency_hz(f.size - 1)]
    truths, raw, _ = chunk(emu)
    assert reply.applies_at_sample == raw.first_sample
    assert reply.drive_hz == raw.drive_frequency_hz == truths[0].drive_frequency_hz
    assert truths[0].cause == "drive"
    assert chunk(emu)[0] == []  # nothing changes: no truth


def test_a_drive_read_changes_nothing(table) -> None:
    emu = ScanEmulator(table, AdcConfig(snr_db=None), one_pixel(3), "sim0", "run1")
    chunk(emu)
    node, sample = emu.node, emu.sample
    reply = emu.drive(None)
    assert reply.ok and reply.requested_hz is None and reply.error is None
    assert reply.drive_hz == emu.frequency_hz() and reply.applies_at_sample == sample
    assert not emu.drive_pending
    truths, raw, _ = chunk(emu)
    assert truths == [] and emu.node == node and raw.drive_frequency_hz == reply.drive_hz
    # a read while a change is pending says what will play
    emu.set_drive(freqs(table)[1])
    assert emu.drive(None).drive_hz == emu.frequency_hz(1)


@pytest.mark.parametrize("hz", [100e3, 200e3, math.nan, math.inf])
def test_a_drive_outside_the_range_is_refused_and_changes_nothing(table, hz) -> None:
    emu = ScanEmulator(table, AdcConfig(snr_db=None), one_pixel(3), "sim0", "run1")
    chunk(emu)
    before = emu.drive(None)
    if math.isfinite(hz):
        reply = emu.drive(m.DriveRequest(drive_hz=hz))
        assert not reply.ok and reply.requested_hz == hz
        f = freqs(table)
        assert f"outside the scan's {f[0]:.6g}..{f[-1]:.6g} Hz" in reply.error
        assert reply.range_hz == before.range_hz and reply.grid_hz == before.grid_hz
    with pytest.raises(ValueError, match="outside the scan's"):
        emu.set_drive(hz)
    assert not emu.drive_pending and emu.drive(None) == before
    truths, _, _ = chunk(emu)
    assert truths == [] and int(table.grid[emu.node]) == 0


def test_the_range_has_half_a_grid_step_of_margin(table) -> None:
    emu = ScanEmulator(table, AdcConfig(snr_db=None), one_pixel(3), "sim0", "run1")
    f = freqs(table)
    assert emu.grid_index(f[-1] + 0.4 * 664) == f.size - 1
    assert emu.grid_index(f[0] - 0.4 * 664) == 0
    with pytest.raises(ValueError):
        emu.grid_index(f[-1] + 0.6 * 664)


def test_a_drive_change_of_several_steps_is_a_jump_without_transient(table) -> None:
    emu = ScanEmulator(table, AdcConfig(snr_db=None), one_pixel(4), "sim0", "run1")
    f = freqs(table)
    chunk(emu)
    src = emu.node
    emu.set_drive(f[4])
    (truth,), raw, _ = chunk(emu)
    assert truth.cause == "drive_jump" and emu.jumps == 1
    assert truth.transient_samples == 0 and truth.settles
    assert emu.node == table.nearest(src, 0, 4) and raw.drive_frequency_hz == emu.frequency_hz(4)
    emu.set_drive(f[5])  # one step: a transient again, no jump counted
    (truth,), _, _ = chunk(emu)
    assert truth.cause == "drive" and emu.jumps == 1 and truth.transient_samples > 0


def test_skip_is_an_overrun_that_goes_on_scanning(table) -> None:
    adc = AdcConfig(snr_db=None)
    spec = sc.SampleSpec(pixels=(4, 1), pixel_s=pixel_s(2), frames=1)
    emu = ScanEmulator(table, adc, spec, "sim0", "run1")
    n = adc.chunk_samples
    chunk(emu), chunk(emu)  # pixel 0
    emu.skip(2)  # pixel 1, whole
    truths, raw, _ = chunk(emu)
    (truth,) = truths
    assert (truth.pixel_x, truth.pixel_y) == sc.raster(spec, 2)
    spp = FS / raw.drive_frequency_hz  # a change of material: at the first period start
    assert truth.cause == "pixel" and 0 <= truth.first_sample - 4 * n <= spp
    assert raw.overrun_samples == 2 * n and raw.first_sample == 4 * n and raw.seq == 2
    assert emu.overrun_samples == 2 * n
    assert chunk(emu)[1].overrun_samples == 0  # counted once
    emu.skip(100)  # past the end: stops there
    assert emu.done and emu.frames(0) == []
    assert emu.overrun_samples == 4 * n


def test_after_its_transient_the_node_plays_its_steady_orbit_exactly(table) -> None:
    """Noiseless: while a change rings the samples leave the node's buffer; from the
    sample its truth says the ring ends, they are the buffer's, period after period."""
    adc = AdcConfig(snr_db=None)
    emu = ScanEmulator(table, adc, one_pixel(20, pixel_s=pixel_s(20)), "sim0", "run1")
    at = emu._at
    s = chunk(emu)[2]
    np.testing.assert_array_equal(s, steady_counts(emu, at, s.size))  # no ring at start
    emu.set_drive(freqs(table)[1])
    got, want, truths = [], [], []
    for _ in range(10):
        at = emu._at
        new, _, s = chunk(emu)
        truths += new
        got.append(s), want.append(steady_counts(emu, at, s.size))
    (truth,) = truths
    got, want = np.concatenate(got), np.concatenate(want)
    ring_end = truth.transient_samples
    assert truth.settles and 0 < ring_end < got.size - adc.chunk_samples
    assert np.abs(got[: adc.chunk_samples] - want[: adc.chunk_samples]).max() > 100
    np.testing.assert_array_equal(got[ring_end:], want[ring_end:])
    # the steady part repeats with the buffer's length
    L = emu._signals[emu.node].L
    tail = got[ring_end:]
    np.testing.assert_array_equal(tail[L:], tail[:-L])


def test_rings_read_ahead_or_when_they_play_give_the_same_samples(table, monkeypatch):
    """The emulator's cache of rings at the ADC's samples (read ahead at construction,
    evicted past its bound) changes nothing of what plays."""
    adc = AdcConfig(snr_db=None)
    spec = sc.SampleSpec(pattern="stripes", stripes=4, pixels=(4, 1), pixel_s=pixel_s(6), frames=1)
    monkeypatch.setattr(ScanEmulator, "CACHE_BYTES", CACHE_BYTES)
    ahead = ScanEmulator(table, adc, spec, "sim0", "run1")
    monkeypatch.setattr(ScanEmulator, "CACHE_BYTES", 1 << 20)  # about one ring
    late = ScanEmulator(table, adc, spec, "sim0", "run1")
    assert ahead._cache_bytes > 64 << 20 and late._cache_bytes <= 1 << 20
    f = freqs(table)
    for c in range(24):
        if c % 6 in (2, 3):  # up two steps, mid-pixel (while the change of material rings)
            g = int(table.grid[ahead.node]) + 1
            ahead.set_drive(f[g]), late.set_drive(f[g])
        a, b = ahead.step(c), late.step(c)
        assert [x[1] for x in a] == [x[1] for x in b]
        np.testing.assert_array_equal(a[-1][2]["samples"], b[-1][2]["samples"])
    assert ahead.done and late.done
    assert late._cache_bytes <= 1 << 20 or len(late._cache) == 1


# --- continuity ----------------------------------------------------------------------


def walk(emu: ScanEmulator, to: int, settle: int) -> np.ndarray:
    """Step the drive from where it is up to grid ``to`` one grid step a chunk, then
    play ``settle`` chunks; the last chunk's samples."""
    f = freqs(emu.table)
    s = chunk(emu)[2]
    for g in range(int(emu.table.grid[emu.node]) + 1, to + 1):
        emu.set_drive(f[g])
        s = chunk(emu)[2]
    for _ in range(settle):
        s = chunk(emu)[2]
    return s


def wait_for_phase(emu: ScanEmulator, lo: float, hi: float) -> np.ndarray:
    """Play chunks until the next one begins at a drive phase (of a period) in [lo, hi)."""
    s = chunk(emu)[2]
    for _ in range(200):
        if lo <= emu.phase / (2 * math.pi) < hi:
            return s
        s = chunk(emu)[2]
    raise AssertionError(f"no chunk began at phase {lo}..{hi}")


def test_a_one_step_drive_change_from_a_steady_orbit_is_continuous(table) -> None:
    """Made early in the period (where the transient, counted from drive phase 0, is
    still the previous orbit's motion), the step leaves no mark beyond the orbit's slope."""
    adc = AdcConfig(snr_db=None, chunk_samples=65536)
    emu = ScanEmulator(table, adc, one_pixel(1000, pixel_s=pixel_s(1000, 65536)), "i", "r")
    g = two_orbits(table, 0)[2]
    walk(emu, g, 30)
    assert emu.node == tapping(table, 0, g) and not emu.ringing
    for to in (g + 1, g):  # up, then back down
        before = wait_for_phase(emu, 0.0, 0.05)
        steady = max_step(before)
        emu.set_drive(freqs(table)[to])
        truths, _, after = chunk(emu)
        assert truths[0].cause == "drive" and truths[0].transient_samples > 0
        assert max_step(before[-1:], after) <= 2 * steady, to
        walk(emu, to, 30)


def test_a_one_step_drive_change_at_any_phase_stays_within_the_documented_error(table):
    """docs/simulator.md: the transient is read from the sample nearest the drive phase
    reached, so the motion just after the step is the previous orbit's to within what
    less than one period at the new frequency changes: at most the orbit's slope times
    the phase the new drive gains in a period (|df| / f of a period)."""
    adc = AdcConfig(snr_db=None, chunk_samples=65536)
    emu = ScanEmulator(table, adc, one_pixel(2000, pixel_s=pixel_s(2000, 65536)), "i", "r")
    f = freqs(table)
    g = two_orbits(table, 0)[2]
    walk(emu, g, 30)
    spp = FS / f[g]
    for lo in (0.25, 0.5, 0.75, 0.9):
        for to in (g + 1, g):
            before = wait_for_phase(emu, lo, lo + 0.1)
            steady = max_step(before)
            emu.set_drive(f[to])
            after = chunk(emu)[2]
            allowed = 2 * steady + steady * spp * 664 / f[g]
            assert max_step(before[-1:], after) <= allowed, (lo, to)
            walk(emu, to, 30)


def test_a_drive_jump_is_continuous_in_phase(table) -> None:
    """No transient, but the new orbit starts at the drive phase reached: the jump is
    the two orbits' difference there, far less than a phase slip would make."""
    adc = AdcConfig(snr_db=None, chunk_samples=65536)
    emu = ScanEmulator(table, adc, one_pixel(100, pixel_s=pixel_s(100, 65536)), "i", "r")
    before = walk(emu, 0, 2)
    emu.set_drive(freqs(table)[3])
    truths, _, after = chunk(emu)
    assert truths[0].cause == "drive_jump" and emu.jumps == 1
    step = abs(int(after[0]) - int(before[-1]))
    nm = table.orbit_nm
    gap = np.abs(nm[emu.node] - nm[table.start_node(0, 0)]).max()
    assert step <= max_step(before) + gap / (adc.volts_per_lsb * adc.nm_per_volt)


@pytest.fixture(scope="module")
def boundaries(table) -> list[dict]:
    """A stripes scan (the material changes at every pixel) at a frequency where both
    tapping orbits land on each other: each boundary's drive phase, the jump across it,
    the steady orbit's largest sample-to-sample step before it."""
    t = table
    g = next(
        g
        for g in two_orbits(t, 0)
        if t.active[tapping(t, 0, g), 0]
        and t.landing[tapping(t, 0, g), 3] == tapping(t, 1, g)
        and t.landing[tapping(t, 1, g), 2] == tapping(t, 0, g)
    )
    adc = AdcConfig(snr_db=None)
    cpp = g + 10
    spec = sc.SampleSpec(
        pattern="stripes", stripes=16, pixels=(16, 1), frames=1, pixel_s=pixel_s(cpp)
    )
    emu = ScanEmulator(t, adc, spec, "sim0", "run1")
    prev = walk(emu, g, cpp - 1 - g)
    out = []
    assert emu.node == tapping(t, 0, g)
    for p in range(1, 16):
        phase, src = emu.phase / (2 * math.pi), emu.node
        truths, _, s = chunk(emu)
        assert truths[0].cause == "pixel" and truths[0].material == spec.materials[p % 2].name
        assert emu.node == tapping(t, p % 2, g) != src
        out.append(
            {"phase": phase, "jump": abs(int(s[0]) - int(prev[-1])), "steady": max_step(prev)}
        )
        for _ in range(cpp - 1):
            prev = chunk(emu)[2]
        assert not emu.ringing  # it settled within the pixel
    return out


def test_a_change_of_material_early_in_the_period_is_continuous(boundaries) -> None:
    """Before the tip reaches the sample (about 3/4 of the way through the period on
    this branch) the new material's transient is still the old orbit's motion."""
    early = [b for b in boundaries if b["phase"] < 0.6]
    assert len(early) >= 4
    for b in early:
        assert b["jump"] <= 2 * b["steady"], b


def test_a_change_of_material_late_in_the_period_is_continuous(boundaries) -> None:
    late = [b for b in boundaries if b["phase"] >= 0.8]
    assert late  # the scan crosses boundaries there too
    for b in late:
        assert b["jump"] <= 2 * b["steady"], b


def test_a_drive_change_while_the_last_one_rings_is_continuous(table) -> None:
    adc = AdcConfig(snr_db=None)
    emu = ScanEmulator(table, adc, one_pixel(20, pixel_s=pixel_s(20)), "sim0", "run1")
    f = freqs(table)
    before = chunk(emu)[2]
    steady = max_step(before)
    emu.set_drive(f[1])  # from the floor onto the big orbit: a long transient
    truths, _, ringing = chunk(emu)
    assert truths[0].transient_samples > 2 * adc.chunk_samples  # still ringing after this
    emu.set_drive(f[2])
    after = chunk(emu)[2]
    # the rings sum; what is left is a drive step's own, at the phase reached (docs/simulator.md)
    spp = FS / f[1]
    allowed = 2 * steady + steady * spp * (f[2] - f[1]) / f[1]
    assert abs(int(after[0]) - int(ringing[-1])) <= allowed
