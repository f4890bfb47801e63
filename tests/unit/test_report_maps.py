"""Per-pixel maps of a scanned sample (replay.maps) and their figure in afm report, on a
synthetic 4 x 3 scan made in memory (no simulator, no network)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from afm_core import keys
from afm_core import messages as m
from replay import maps, mcap_io, report
from tests import synthetic_scan as scan
from tests.synthetic_scan import DRIVE, EMPTY, NX, NY, PERIODS, L, amplitude_of, h6_of

PNG = b"\x89PNG\r\n\x1a\n"
MATERIALS = ("silicon", "polymer")  # material 1 on the right half
T0 = 1_000


def env(seq: int = 0) -> dict:
    return scan.env("scan1", seq, T0)


def material_of(x: int, y: int) -> str:
    return MATERIALS[x >= 2]


def truth(
    first: int,
    n: int,
    x: int = -1,
    y: int = -1,
    cause: str = "pixel",
    f_hz: float = 160e3,
    mode2: bool = False,
    seq: int = 0,
) -> m.Truth:
    return scan.truth(first, n, x, y, cause, f_hz, mode2, seq=seq, materials=MATERIALS, t0=T0)


def scan_truths() -> list[m.Truth]:
    """A truth at every pixel's start, raster order; one drive change in DRIVE."""
    return scan.scan_truths(materials=MATERIALS, t0=T0)


def scan_periods(orders=(1, 2, 6, 17)) -> tuple[m.PeriodScalars, dict[str, np.ndarray]]:
    """PERIODS periods in every pixel but EMPTY, amplitude and 6th harmonic by pixel."""
    return scan.periods(orders=orders, sample_rate_hz=250e6, t0=T0)


def flags(n: int, active: list[bool]) -> m.ModeFlags:
    return m.ModeFlags(
        probability={"harmonic": [0.9 if a else 0.1 for a in active]},
        active={"harmonic": active},
        threshold={"harmonic": 0.5},
        alert_source="harmonic",
        units=[1],
        activation=[],  # no hidden units: that figure is left out (faster)
    )


def scan_modes(period_index: np.ndarray, start: np.ndarray) -> m.Modes:
    """Two windows a pixel (its periods 0 and 5); mode 2 flagged in the polymer, and in
    pixel (0, 0) in its first window only; no mode 3 flagged."""
    pi, active = [], []
    for k in range(0, period_index.size, 5):
        x, y = (int(start[k]) // L) % NX, (int(start[k]) // L) // NX
        pi.append(int(period_index[k]))
        active.append(material_of(x, y) == "polymer" or (x, y, k % 10) == (0, 0, 0))
    pi.append(int(period_index[-1]) + 1000)  # a window whose period was not recorded
    active.append(True)
    n = len(pi)
    return m.Modes.make(
        **env(),
        n_windows=n,
        period_index=pi,
        drive_frequency_hz=[160e3] * n,
        source_seq=[0] * n,
        source_t_ns=[0] * n,
        raw_seq=[0] * n,
        mode2=flags(n, active),
        mode3=flags(n, [False] * n),
        forecast_nrmse=[None] * n,
        forecast_lag_periods=[None] * n,
        rule="r",
        model="t",
    )


CONFIG = {"scan": True, "sample": {"pixels": [NX, NY], "materials": ["silicon", "polymer"]}}


def scan_run(orders=(1, 2, 6, 17), config=CONFIG) -> report.Run:
    run = report.Run()
    msg, arrays = scan_periods(orders)
    report.add(run, m.Decoded(msg, arrays))
    run.truth = scan_truths()
    run.modes = [scan_modes(arrays["period_index"], arrays["start_sample"])]
    run.config = dict(config)
    return run


def test_maps_hold_the_mean_of_each_pixel_and_nan_where_it_has_none():
    run = scan_run()
    pm = maps.pixel_maps(run, report.window_flags(run.modes))
    assert (pm.nx, pm.ny) == (NX, NY)
    for a in (pm.amplitude_nm, pm.harmonic_nm[6], pm.harmonic_nm[17], pm.drive_khz):
        assert a.shape == (NY, NX)
    assert pm.material_names == ["silicon", "polymer"]
    want = np.array([[int(material_of(x, y) == "polymer") for x in range(NX)] for y in range(NY)])
    assert (pm.material == want).all() and pm.material.dtype.kind == "i"
    for y in range(NY):
        for x in range(NX):
            if (x, y) == EMPTY:
                assert math.isnan(pm.amplitude_nm[y, x]) and math.isnan(pm.harmonic_nm[6][y, x])
                assert math.isnan(pm.flagged[2][y, x]) and pm.periods[y, x] == 0
                continue
            assert pm.amplitude_nm[y, x] == pytest.approx(amplitude_of(x, y), abs=1e-5)
            assert pm.harmonic_nm[6][y, x] == pytest.approx(h6_of(x, y))
            assert pm.harmonic_nm[17][y, x] == pytest.approx(0.02)
            assert pm.periods[y, x] == PERIODS and pm.windows[y, x] == 2
            flagged = 1.0 if material_of(x, y) == "polymer" else 0.5 if (x, y) == (0, 0) else 0
            assert pm.flagged[2][y, x] == flagged and pm.flagged[3][y, x] == 0.0
    assert pm.pixels_mapped == NX * NY - 1 and pm.pixels_visited == NX * NY
    assert pm.missing_harmonics == [] and (pm.samples == L).all()


def test_the_held_drive_frequency_and_truth_are_weighted_by_time():
    """A quarter of DRIVE's pixel at 160 kHz, then 170 kHz with mode 2 active: 167.5 kHz
    and 0.75 of its time (a mean over the two truths would say 165 and 0.5)."""
    pm = maps.pixel_maps(scan_run())
    x, y = DRIVE
    assert pm.drive_khz[y, x] == pytest.approx(167.5)
    assert pm.truth_active[2][y, x] == pytest.approx(0.75)
    others = np.ones((NY, NX), bool)
    others[y, x] = False
    assert np.allclose(pm.drive_khz[others], 160.0) and (pm.truth_active[2][others] == 0).all()
    assert (pm.truth_active[3] == 0).all()
    assert np.isnan(pm.flagged[2]).all()  # no flags given: no flag maps


def test_grid_and_materials_come_from_the_truth_without_a_config_and_a_missing_harmonic():
    run = scan_run(orders=(1, 2, 6), config={})
    pm = maps.pixel_maps(run)
    assert (pm.nx, pm.ny) == (NX, NY)  # max + 1 of the truth's pixels
    assert pm.material_names == ["silicon", "polymer"]  # order of first appearance
    # the simulator's config lists its materials as objects with a name
    listed = {"sample": {"materials": [{"name": "polymer"}, {"name": "silicon"}]}}
    assert maps.material_names(run.truth, listed) == ["polymer", "silicon"]
    assert pm.missing_harmonics == [17] and np.isnan(pm.harmonic_nm[17]).all()
    assert np.isfinite(pm.harmonic_nm[6]).sum() == NX * NY - 1
    # a pixel span ends where the next pixel begins, not at a drive change within it
    spans = maps._truth_table(run.truth, NX, pm.material_names)[-1]
    assert spans.start.size == NX * NY and (spans.end - spans.start == L).all()


def test_map_auc_ranks_pixels_with_ties_counted_half():
    mat = np.array([[0, 0, 1, 1], [0, 0, 1, 1]])
    assert maps.map_auc(mat * 2.0 + 1, mat) == 1.0
    assert maps.map_auc(-mat * 1.0, mat) == 0.0
    assert maps.map_auc(np.full(mat.shape, 3.0), mat) == 0.5
    # 0, 1 against 1, 2: three pairs higher, one tied -> 3.5 / 4
    assert maps.map_auc(np.array([0.0, 1.0, 1.0, 2.0]), np.array([0, 0, 1, 1])) == 0.875
    # NaN values and other materials left out; a material without pixels: NaN
    v = np.array([np.nan, 0.0, 5.0, 9.0, np.nan])
    assert maps.map_auc(v, np.array([1, 0, 1, 2, 0])) == 1.0
    assert math.isnan(maps.map_auc(np.ones(3), np.zeros(3, int)))
    assert math.isnan(maps.map_auc(np.array([np.nan, 1.0]), np.array([1, 0])))
    c = maps.map_contrast(-mat * 1.0, mat, ["silicon", "polymer"])
    assert c["auc"] == 0.0 and c["higher"] == "silicon" and (c["n0"], c["n1"]) == (4, 4)
    assert maps.map_contrast(np.ones(3), np.array([0, 0, 0]))["auc"] is None


def test_the_6th_harmonic_map_separates_the_materials():
    pm = maps.pixel_maps(scan_run())
    assert maps.map_auc(pm.harmonic_nm[6], pm.material) == 1.0
    assert maps.map_auc(pm.harmonic_nm[17], pm.material) == 0.5  # constant


def write(path, run: report.Run, start: bool = True) -> None:
    f = mcap_io.McapFile(path, fsync_on_close=False)
    t = 10**18
    if start:
        rs = m.RunStart.make(
            **env(), software_version="1", sample_rate_hz=250e6, chunk_samples=L, config=CONFIG
        )
        f.write(keys.key("sim0", keys.RUN_START), bytes(m.encode(rs)), t)
    for tr in run.truth:
        f.write(keys.key("sim0", keys.TRUTH), bytes(m.encode(tr)), t := t + 1)
    msg, arrays = scan_periods()
    f.write(keys.key("sim0", keys.PERIODS), bytes(m.encode(msg, arrays)), t := t + 1)
    for x in run.modes:
        f.write(keys.key("sim0", keys.MODES), bytes(m.encode(x)), t := t + 1)
    f.close()


def test_report_draws_the_maps_of_a_scan(tmp_path):
    rec = tmp_path / "scan.mcap"
    write(rec, scan_run())
    (run,) = report.read(rec).values()
    assert run.config == CONFIG and run.harmonic_orders == [1, 2, 6, 17]
    r = report.make_report(rec, tmp_path / "r")
    assert (tmp_path / "r" / "maps.png").read_bytes()[:8] == PNG
    info = r["figures"]["maps.png"]
    assert (info["nx"], info["ny"], info["pixels_mapped"]) == (NX, NY, NX * NY - 1)
    assert info["auc_h6"] == 1.0 and info["contrast"][6]["higher"] == "polymer"
    assert r["maps"] == {"pixels": 12, "pixels_mapped": 11, "auc_h6": 1.0, "auc_h17": 0.5}
    assert "maps.png" not in r["skipped"] and "maps.png" not in r["missing"]
    page = (tmp_path / "r" / "index.html").read_text()
    assert '<img src="maps.png"' in page
    assert "<th>AUC of the 6th-harmonic map</th><td>1.000</td>" in page
    (cap,) = [c for c in re.findall(r"<figcaption>(.*?)</figcaption>", page) if "maps.png" in c]
    assert "6th-harmonic map 1.000" in cap and "polymer higher" in cap
    assert not set("{}[]") & set(cap)


def test_report_of_a_sweep_leaves_the_maps_out_and_says_why(tmp_path):
    run = scan_run()
    run.truth = [truth(0, NX * NY * L, cause="sweep")]
    rec = tmp_path / "sweep.mcap"
    write(rec, run, start=False)
    r = report.make_report(rec, tmp_path / "r")
    assert "maps.png" not in r["figures"] and "maps" not in r
    assert r["skipped"]["maps.png"].startswith("not a scan")
    assert not (tmp_path / "r" / "maps.png").exists()
    page = (tmp_path / "r" / "index.html").read_text()
    assert "maps.png left out: not a scan" in page
