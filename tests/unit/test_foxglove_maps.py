"""The live maps of a scanned sample (afm_core/foxglove_views.py: ScanMaps) on a synthetic
4 x 3 scan made here, and the bridge that draws them (services/foxglove.py) with an MCAP
file as its only sink: no network, no simulator."""

from __future__ import annotations

import json

import foxglove
import numpy as np
import pytest
from mcap.reader import make_reader

from afm_core import foxglove_views as views
from afm_core import keys
from afm_core import messages as m
from services import foxglove as bridge_mod
from tests.synthetic_scan import (
    DRIVE,
    EMPTY,
    NX,
    NY,
    PERIODS,
    L,
    amplitude_of,
    env,
    h6_of,
    scan_truths,
    truth,
)
from tests.synthetic_scan import periods as scan_periods


def run_start(run: str = "scan1", scan: bool = True, pixels=(NX, NY)) -> m.RunStart:
    config = {"scan": scan, "sample": {"pixels": list(pixels)}} if scan else {"scan": False}
    return m.RunStart.make(
        **env(run),
        software_version="test",
        sample_rate_hz=25e6,
        chunk_samples=65536,
        config=config,
    )


def run_stop(run: str = "scan1") -> m.RunStop:
    return m.RunStop.make(**env(run), status="completed", chunks=1, samples=NX * NY * L)


def periods(
    pixels=None, run: str = "scan1", orders=(1, 2, 6, 17)
) -> tuple[m.PeriodScalars, dict[str, np.ndarray]]:
    """PERIODS periods in each of ``pixels`` (default: every pixel but EMPTY), as the
    bridge receives them: encoded and decoded."""
    msg, arrays = scan_periods(pixels, run, orders)
    d = m.decode(m.encode(msg, arrays), expect=m.PeriodScalars)
    return d.msg, d.arrays


def scanned(run: str = "scan1") -> views.ScanMaps:
    maps = views.ScanMaps()
    maps.start(run_start(run))
    for t in scan_truths(run):
        maps.add_truth(t)
    maps.add_periods(*periods(run=run))
    maps.stop(run_stop(run))
    return maps


def test_maps_average_each_pixels_periods_and_weigh_the_drive_by_time() -> None:
    maps = scanned()
    got = maps.maps()
    assert set(got) == set(views.MAP_NAMES)
    assert all(v.shape == (NY, NX) for v in got.values())
    want_amp = np.array([[amplitude_of(x, y) for x in range(NX)] for y in range(NY)])
    want_amp[EMPTY[1], EMPTY[0]] = np.nan
    np.testing.assert_allclose(got["amplitude"], want_amp, rtol=1e-6)
    want_h6 = np.array([[h6_of(x, y) for x in range(NX)] for y in range(NY)])
    want_h6[EMPTY[1], EMPTY[0]] = np.nan
    np.testing.assert_allclose(got["h6"], want_h6, rtol=1e-6)
    assert np.nanmax(np.abs(got["h17"] - 0.02)) < 1e-6
    # the drive: 160 kHz a quarter of the pixel, 170 kHz the rest; mode 2 the same 3/4
    drive = got["drive"]
    assert drive[DRIVE[1], DRIVE[0]] == pytest.approx(167.5)
    assert got["mode2"][DRIVE[1], DRIVE[0]] == pytest.approx(0.75)
    others = np.ones((NY, NX), bool)
    others[DRIVE[1], DRIVE[0]] = False
    assert np.allclose(drive[others], 160.0) and np.all(got["mode2"][others] == 0)
    # the pixel without periods still has the truth's drive
    assert np.isnan(got["amplitude"][EMPTY[1], EMPTY[0]]) and drive[EMPTY[1], EMPTY[0]] == 160
    c = maps.take_counts()
    assert c["periods_placed"] == (NX * NY - 1) * PERIODS and not c["periods_unplaced"]


def test_the_pixel_under_the_tip_shows_its_drive_before_its_next_truth() -> None:
    maps = views.ScanMaps()
    maps.start(run_start())
    maps.add_truth(truth(0, L, 0, 0, f_hz=165e3))
    got = maps.maps()
    assert got["drive"][0, 0] == pytest.approx(165.0) and np.isnan(got["drive"][0, 1])
    assert maps.pixel == (0, 0)


def test_periods_before_their_truth_wait_for_it() -> None:
    maps = views.ScanMaps()
    maps.start(run_start())
    maps.add_periods(*periods())  # every period before any truth
    assert maps.waiting == (NX * NY - 1) * PERIODS and maps.maps() == {}
    truths = scan_truths()
    for t in truths[:5]:
        maps.add_truth(t)
    # pixels 0-3 and (0, 1) placed; the rest past the newest truth's span still wait
    assert maps.waiting == (NX * NY - 1 - 5) * PERIODS
    for t in truths[5:]:
        maps.add_truth(t)
    assert maps.waiting == 0
    assert maps.maps()["amplitude"][2, 3] == pytest.approx(amplitude_of(3, 2))
    # periods of the next run, before its start and its truths: they wait for them
    maps.add_periods(*periods(run="scan2"))
    assert maps.waiting == (NX * NY - 1) * PERIODS
    maps.start(run_start("scan2"))
    for t in scan_truths("scan2"):
        maps.add_truth(t)
    assert maps.waiting == 0 and maps.run_id == "scan2"
    assert maps.maps()["amplitude"][0, 0] == pytest.approx(amplitude_of(0, 0))


def test_the_wait_is_bounded() -> None:
    maps = views.ScanMaps(max_pending=25)
    maps.start(run_start())
    maps.add_periods(*periods())  # 110 periods, no truth
    assert maps.waiting == 25
    assert maps.take_counts()["periods_overflow"] == (NX * NY - 1) * PERIODS - 25


def test_a_new_run_starts_the_maps_over() -> None:
    maps = scanned()
    assert maps.is_scan and np.isfinite(maps.maps()["amplitude"]).sum() == NX * NY - 1
    maps.start(run_start("scan2", pixels=(2, 2)))
    assert maps.run_id == "scan2" and not maps.is_scan and maps.maps() == {}
    maps.add_truth(truth(0, L, 1, 1, run="scan2"))
    maps.add_periods(*periods([(0, 0)], run="scan2"))  # sample 0-9000: pixel (1, 1)'s span
    got = maps.maps()
    assert got["amplitude"].shape == (2, 2)
    assert got["amplitude"][1, 1] == pytest.approx(amplitude_of(0, 0))
    assert np.isnan(got["amplitude"]).sum() == 3
    maps.add_periods(*periods(run="scan1"))  # late, of the run before: gone with its maps
    assert maps.waiting == 0 and maps.take_counts()["periods_other_run"] >= 110
    # a run that scans nothing has no maps, whatever its periods
    maps.start(run_start("sweep", scan=False))
    maps.add_truth(truth(0, L, run="sweep"))
    maps.add_periods(*periods(run="sweep"))
    assert not maps.is_scan and maps.maps() == {} and maps.waiting == 0


def test_a_pixel_scanned_again_starts_afresh() -> None:
    maps = scanned()
    n = NX * NY * L
    maps.stopped = False
    maps.add_truth(truth(n, L, 0, 0, f_hz=170e3))
    msg, arrays = periods([(0, 0)])
    arrays = {**arrays, "start_sample": arrays["start_sample"] + n}
    arrays["amplitude_nm"] = np.full(PERIODS, 3.0, np.float32)
    maps.add_periods(msg, arrays)
    got = maps.maps()
    assert got["amplitude"][0, 0] == pytest.approx(3.0) and got["drive"][0, 0] == 170.0
    # a late period of the first visit is not mixed into the second
    maps.take_counts()
    late = {k: v[:1] for k, v in periods([(0, 0)])[1].items()}
    maps.add_periods(msg.model_copy(update={"n_periods": 1}), late)
    assert maps.take_counts()["periods_unplaced"] == 1
    assert maps.maps()["amplitude"][0, 0] == pytest.approx(3.0)


def test_a_truth_past_the_declared_pixels_is_refused_and_changes_nothing() -> None:
    maps = scanned()
    before = maps.maps()
    # a pixel past MAX_PIXELS or a sample index no run reaches: no Truth is made of them
    # (a payload saying so is refused when decoded)
    for x, y, first in ((0, 10**6, NX * NY * L), (1, 1, 2**62 + 1)):
        with pytest.raises(ValueError):
            truth(first, L, x, y)
    for bad in (
        truth(NX * NY * L, L, NX, 0),  # one column past the declared ones
        truth(NX * NY * L, L, 0, m.MAX_PIXELS - 1),  # a line past them
        truth(0, L, 1, 1),  # earlier than the last truth
        truth(2**62 - L // 2, L, 1, 1),  # a sample index no run reaches
    ):
        with pytest.raises(m.MessageError) as exc:
            maps.add_truth(bad)
        assert exc.value.reason in ("pixel_out_of_range", "out_of_order", "implausible_samples")
    after = maps.maps()
    assert all(np.array_equal(before[k], after[k], equal_nan=True) for k in before)
    assert maps.nx == NX and maps.ny == NY
    # without a RunStart the maps grow to the truths' pixels, never past MAX_PIXELS
    fresh = views.ScanMaps()
    assert fresh.maps() == {}
    fresh.add_truth(truth(0, L, 20, 2, run="unstarted"))
    assert fresh.maps()["drive"].shape == (3, 21) and fresh._a["t"].shape == (16, 32)
    # a RunStart with pixels no scan has: refused, the maps then grow as without one
    with pytest.raises(m.MessageError) as exc:
        fresh.start(run_start("huge", pixels=(10**9, 10**9)))
    assert exc.value.reason == "bad_pixels" and fresh.maps() == {}


def test_frames_are_rgb8_with_the_range_in_the_legend() -> None:
    images, legend = scanned().frames()
    assert [i.name for i in images] == list(views.MAP_NAMES)
    k = legend.scale
    assert k == views.MAP_SIDE // NX
    amp = images[0]
    assert (amp.width, amp.height) == (NX * k, NY * k) and len(amp.data) == 3 * NX * NY * k * k
    rgb = np.frombuffer(amp.data, np.uint8).reshape(NY * k, NX * k, 3)
    assert tuple(rgb[EMPTY[1] * k, EMPTY[0] * k]) == views.NO_DATA
    assert tuple(rgb[0, 0]) == tuple(views.COLORMAP[0])  # the lowest amplitude
    assert tuple(rgb[-1, -1]) == tuple(views.COLORMAP[255])  # the highest
    assert legend.min["amplitude"] == pytest.approx(10.0)
    assert legend.max["amplitude"] == pytest.approx(amplitude_of(NX - 1, NY - 1))
    assert (legend.min["mode2"], legend.max["mode2"]) == (0.0, 1.0)
    assert legend.pixels_mapped == NX * NY - 1 and legend.periods == (NX * NY - 1) * PERIODS
    assert amp.caption.startswith("amplitude 10 to 21") and amp.caption.endswith("nm")
    assert views.MapLegend.json_schema()["title"] == "afm.view.MapLegend"


# --- the bridge ----------------------------------------------------------------------


def bridge(tmp_path):
    ctx = foxglove.Context()
    path = tmp_path / "bridge.mcap"
    writer = foxglove.open_mcap(path, allow_overwrite=True, context=ctx)  # a sink of all
    settings = bridge_mod.BridgeSettings(port=0)
    intake = bridge_mod.Intake(settings)
    intake.gates.clear()  # no thinning: the test puts faster than any rate
    return bridge_mod.Bridge(settings, "sim0", intake, ctx), intake, writer, path


def put(intake, name: str, msg, arrays=None) -> None:
    stream = next(s for s, (names, _) in bridge_mod.STREAMS.items() if name in names)
    intake.put(stream, keys.key("sim0", name), bytes(m.encode(msg, arrays)))


def recorded(path) -> dict[str, list[tuple[str, bytes]]]:
    out: dict[str, list[tuple[str, bytes]]] = {}
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append((schema.name, msg.data))
    return out


def test_the_bridge_draws_the_maps_about_once_a_second_while_scanning(tmp_path) -> None:
    b, intake, writer, path = bridge(tmp_path)
    # a sweep first: no maps
    put(intake, keys.RUN_START, run_start("sweep", scan=False))
    put(intake, keys.TRUTH, truth(0, L, run="sweep"))
    put(intake, keys.PERIODS, *periods(run="sweep"))
    b.step(now=0.0)
    put(intake, keys.RUN_START, run_start())
    truths = scan_truths()
    for t in truths[:6]:
        put(intake, keys.TRUTH, t)
    put(intake, keys.PERIODS, *periods())
    b.step(now=10.0)
    for t in truths[6:]:
        put(intake, keys.TRUTH, t)
    b.step(now=10.5)  # half a second later: no frame yet
    # a forged truth far outside the declared raster: counted, nothing allocated
    put(intake, keys.TRUTH, truth(NX * NY * L, L, m.MAX_PIXELS - 1, m.MAX_PIXELS - 1, seq=99))
    b.step(now=11.1)
    put(intake, keys.RUN_STOP, run_stop())
    b.step(now=11.2)  # the stop: its last frame
    b.step(now=20.0)  # nothing changed since, nor scanned: nothing
    writer.close()
    c = b.snapshot()
    assert c["published_maps"] == 3, c
    assert c["rejected_truth_pixel_out_of_range"] == 1, c
    assert c["maps_periods_placed"] == (NX * NY - 1) * PERIODS, c
    got = recorded(path)
    for name in views.MAP_NAMES:
        frames = got[views.map_topic("sim0", name)]
        assert len(frames) == 3 and {s for s, _ in frames} == {"foxglove.RawImage"}
    legends = [json.loads(d) for s, d in got[views.map_topic("sim0", "legend")]]
    assert [x["run_id"] for x in legends] == ["scan1"] * 3
    last = legends[-1]
    assert (last["columns"], last["lines"]) == (NX, NY)
    assert last["max"]["amplitude"] == pytest.approx(amplitude_of(NX - 1, NY - 1))
    assert b.maps.nx == NX and b.maps._a["t"].shape == (NY, NX)


def test_the_layout_has_a_panel_for_each_map() -> None:
    text = bridge_mod.layout("sim0").to_json()
    for name in (*views.MAP_NAMES, "legend"):
        assert views.map_topic("sim0", name) in text
