"""maps: per-pixel maps of a scanned sample, from what a recording holds (numpy only).

While a sample is scanned the simulator's truth names the pixel under the tip
(``pixel_x``, ``pixel_y``, ``material``): one truth at the start of every pixel (cause
``pixel``) and one at every drive change within it (``drive``, ``drive_jump``). A truth's
state lasts from its ``first_sample`` to the next truth's, and at most its
``n_samples`` (the pixel's samples left when it was published). A pixel's span runs
from the first truth of the pixel to the next truth that begins another pixel (or is no
pixel at all), and at most to the end its last truth gives.

``pixel_maps`` places every recorded period (by its ``start_sample``) and every analysed
window (by its period's start sample) in the span it falls in, and averages them per
pixel: the compositional-contrast images of tapping-mode AFM (amplitude, the 6th and
17th harmonics), the share of windows flagged for modes 2 and 3, and, from the truth,
the share of the pixel's time each mode was active and the drive frequency held.
``map_auc`` and ``map_contrast`` say how well a map tells material 0 from material 1.

A pixel scanned more than once (a repeated scan) averages over every visit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from afm_core import messages as m

#: the harmonic orders the maps draw
HARMONICS = (6, 17)
#: truth causes that begin a pixel
PIXEL = "pixel"


@dataclass
class PixelMaps:
    """Per-pixel maps, each [ny, nx] (lines, columns); NaN where there is no data."""

    nx: int
    ny: int
    #: mean amplitude_nm of the periods in the pixel
    amplitude_nm: np.ndarray
    #: mean amplitude of u at that harmonic of the drive (nm); all NaN if not recorded
    harmonic_nm: dict[int, np.ndarray]
    #: share of the analysed windows in the pixel flagged for the mode (alert source)
    flagged: dict[int, np.ndarray]
    #: share of the pixel's samples with the truth's mode active (time-weighted)
    truth_active: dict[int, np.ndarray]
    #: drive frequency held, time-weighted over the pixel, kHz
    drive_khz: np.ndarray
    #: index into ``material_names`` (int; -1 where no truth names the pixel)
    material: np.ndarray
    material_names: list[str]
    #: periods, analysed windows and truth samples in each pixel (int)
    periods: np.ndarray
    windows: np.ndarray
    samples: np.ndarray
    #: the orders of the recorded harmonics; the ones of HARMONICS not among them
    harmonic_orders: list[int] = field(default_factory=list)
    missing_harmonics: list[int] = field(default_factory=list)

    @property
    def pixels_mapped(self) -> int:
        """Pixels with at least one recorded period."""
        return int((self.periods > 0).sum())

    @property
    def pixels_visited(self) -> int:
        """Pixels some truth names."""
        return int((self.samples > 0).sum())


def is_scan(truth: list) -> bool:
    """True when some truth names a pixel (a scanned sample)."""
    return any(t.pixel_x >= 0 and t.pixel_y >= 0 for t in truth)


def material_names(truth: list, config: dict[str, Any] | None = None) -> list[str]:
    """The materials in index order: those ``config["sample"]["materials"]`` names (a
    list of names, of objects with a ``name``, or a mapping by name), then any other
    the truth names, in order of first appearance."""
    names: list[str] = []
    sample = (config or {}).get("sample")
    listed = (sample.get("materials") if isinstance(sample, dict) else None) or []
    if isinstance(listed, dict):
        listed = list(listed)
    for x in listed:
        name = x.get("name") if isinstance(x, dict) else x
        if isinstance(name, str) and name not in names:
            names.append(name)
    for t in sorted(truth, key=lambda t: t.first_sample):
        if t.pixel_x >= 0 and t.material and t.material not in names:
            names.append(t.material)
    return names


def _grid(truth: list, config: dict[str, Any] | None) -> tuple[int, int]:
    """(nx, ny): config["sample"]["pixels"] when given, never smaller than the truth's."""
    nx = max(t.pixel_x for t in truth) + 1
    ny = max(t.pixel_y for t in truth) + 1
    sample = (config or {}).get("sample")
    pixels = sample.get("pixels") if isinstance(sample, dict) else None
    if (
        isinstance(pixels, list | tuple)
        and len(pixels) == 2
        and all(type(v) is int and 1 <= v <= m.MAX_PIXELS for v in pixels)
    ):  # a recording's config is not trusted: a forged one cannot size the maps
        nx, ny = max(nx, pixels[0]), max(ny, pixels[1])
    return nx, ny


@dataclass
class Spans:
    """The pixel spans of a scan in sample order: [start, end) and the flat pixel."""

    start: np.ndarray
    end: np.ndarray
    pixel: np.ndarray

    def locate(self, sample: np.ndarray) -> np.ndarray:
        """The flat pixel each sample index lies in; -1 outside every span."""
        sample = np.asarray(sample, float)
        if not self.start.size:
            return np.full(sample.shape, -1)
        g = np.searchsorted(self.start, sample, side="right") - 1
        ok = (g >= 0) & (sample < self.end[np.clip(g, 0, None)])
        return np.where(ok, self.pixel[np.clip(g, 0, None)], -1)


def _truth_table(truth: list, nx: int, names: list[str]):
    """The truths in sample order, each one's state's end, the spans, and per flat
    pixel its samples, mode 2 and 3 samples, drive Hz x samples and material."""
    ts = sorted(truth, key=lambda t: t.first_sample)
    first = np.array([t.first_sample for t in ts], np.int64)
    own_end = first + np.array([t.n_samples for t in ts], np.int64)
    nxt = np.append(first[1:], np.iinfo(np.int64).max)
    scan = [t.pixel_x >= 0 and t.pixel_y >= 0 for t in ts]
    # a new group at each truth that begins a pixel, leaves the scan, or names another pixel
    group: list[int] = []
    for i, t in enumerate(ts):
        same = (
            i
            and scan[i]
            and scan[i - 1]
            and t.cause != PIXEL
            and (t.pixel_x, t.pixel_y) == (ts[i - 1].pixel_x, ts[i - 1].pixel_y)
        )
        group.append(group[-1] if same else (group[-1] + 1 if group else 0))
    g = np.array(group)
    last = np.append(g[1:] != g[:-1], True)  # last truth of its group
    heads = np.flatnonzero(np.append(True, g[1:] != g[:-1]))
    # a span ends where the next group begins, and no later than its last truth says
    span_end = np.minimum(nxt[last], own_end[last])
    span_start = first[heads]
    end = np.minimum(np.minimum(nxt, own_end), span_end[g])
    duration = np.clip(end - first, 0, None).astype(float)
    flat = np.array(
        [t.pixel_y * nx + t.pixel_x if s else -1 for t, s in zip(ts, scan, strict=True)]
    )
    keep = np.array([scan[i] for i in heads], bool)
    spans = Spans(span_start[keep], span_end[keep], flat[heads][keep])
    mat = np.array([names.index(t.material) if t.material in names else -1 for t in ts])
    return ts, flat, duration, mat, spans


def _mean(flat: np.ndarray, values: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(mean of the finite ``values`` per flat pixel (NaN where none), their count)."""
    values = np.asarray(values, float)
    ok = (flat >= 0) & np.isfinite(values)
    count = np.bincount(flat[ok], minlength=n)
    total = np.bincount(flat[ok], weights=values[ok], minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan), count


def pixel_maps(run, flags=None) -> PixelMaps | None:
    """The per-pixel maps of a report ``Run`` (its ``truth``, ``periods`` with
    ``harmonics_nm`` a column per order of HARMONICS, ``harmonic_orders`` the orders
    recorded, and ``config``: RunStart's), with the window flags ``flags`` (a
    ``report.WindowFlags``: ``report.window_flags(run.modes)``; None: no flag maps).
    None when no truth names a pixel (not a scan)."""
    truth = list(run.truth)
    if not is_scan(truth):
        return None
    config = getattr(run, "config", None) or {}
    nx, ny = _grid([t for t in truth if t.pixel_x >= 0 and t.pixel_y >= 0], config)
    n = nx * ny
    names = material_names(truth, config)
    ts, flat, duration, mat, spans = _truth_table(truth, nx, names)

    def image(a: np.ndarray) -> np.ndarray:
        return np.asarray(a).reshape(ny, nx)

    inside = flat >= 0
    samples = np.bincount(flat[inside], weights=duration[inside], minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):

        def weighted(v: np.ndarray) -> np.ndarray:
            w = np.bincount(flat[inside], weights=(duration * v)[inside], minlength=n)
            return image(np.where(samples > 0, w / np.where(samples > 0, samples, 1), np.nan))

        truth_active = {
            k: weighted(np.array([getattr(t, f"mode{k}_active") for t in ts], float))
            for k in (2, 3)
        }
        drive_khz = weighted(np.array([t.drive_frequency_hz for t in ts]) / 1e3)
    material = np.full(n, -1)
    # the material of each pixel: its first truth's (a later visit does not change it)
    for i in np.flatnonzero(inside)[::-1]:
        material[flat[i]] = mat[i]

    p = {k: np.concatenate(v) for k, v in run.periods.items()} if run.periods else {}
    orders = list(getattr(run, "harmonic_orders", []) or [])
    nan = np.full((ny, nx), np.nan)
    harmonic = {h: nan.copy() for h in HARMONICS}
    if p:
        where = spans.locate(p["start_sample"])
        amplitude, periods = _mean(where, p["amplitude_nm"], n)
        for j, h in enumerate(HARMONICS):
            if h in orders and "harmonics_nm" in p:
                harmonic[h] = image(_mean(where, p["harmonics_nm"][:, j], n)[0])
        amplitude = image(amplitude)
    else:
        amplitude, periods = nan.copy(), np.zeros(n, np.int64)
    flagged = {k: nan.copy() for k in (2, 3)}
    windows = np.zeros(n, np.int64)
    if flags is not None and p and flags.period_index.size:
        order = np.argsort(p["period_index"], kind="stable")
        pi = p["period_index"][order]
        k = np.clip(np.searchsorted(pi, flags.period_index), 0, pi.size - 1)
        known = pi[k] == flags.period_index  # a window whose period was not recorded: none
        where = np.where(known, spans.locate(p["start_sample"][order][k]), -1)
        for mode in (2, 3):
            share, windows = _mean(where, np.asarray(flags.flag[mode], float), n)
            flagged[mode] = image(share)
    return PixelMaps(
        nx=nx,
        ny=ny,
        amplitude_nm=amplitude,
        harmonic_nm=harmonic,
        flagged=flagged,
        truth_active=truth_active,
        drive_khz=drive_khz,
        material=image(material),
        material_names=names,
        periods=image(periods).astype(np.int64),
        windows=image(windows).astype(np.int64),
        samples=image(samples).astype(np.int64),
        harmonic_orders=orders,
        missing_harmonics=[h for h in HARMONICS if h not in orders],
    )


def map_auc(values: np.ndarray, materials: np.ndarray) -> float:
    """The rank AUC (Mann-Whitney) of a map's pixel values, material 1 against material 0:
    the chance that a pixel of material 1 has the higher value, ties counted half (1.0:
    every material 1 pixel above every material 0 one; 0.5: no contrast; below 0.5:
    material 0 higher). Pixels of other materials and NaN values are left out; NaN when
    either material has no pixel left."""
    v = np.asarray(values, float).ravel()
    mat = np.asarray(materials).ravel()
    ok = np.isfinite(v) & ((mat == 0) | (mat == 1))
    v, pos = v[ok], mat[ok] == 1
    n1 = int(pos.sum())
    n0 = int(pos.size - n1)
    if n0 == 0 or n1 == 0:
        return float("nan")
    _, inverse, counts = np.unique(v, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    ranks = (ends - (counts - 1) / 2.0)[inverse.ravel()]  # 1-based, ties averaged
    u = ranks[pos].sum() - n1 * (n1 + 1) / 2.0
    return float(u / (n0 * n1))


def map_contrast(
    values: np.ndarray, materials: np.ndarray, names: list[str] | None = None
) -> dict[str, Any]:
    """``map_auc`` with what it compares: ``auc`` (None where NaN), ``higher`` (the name,
    or index, of the material with the higher values; None at 0.5 or without an AUC),
    the pixels ``n0``, ``n1`` and the mean values ``mean0``, ``mean1`` of materials 0
    and 1 (None where there is none)."""
    v = np.asarray(values, float)
    mat = np.asarray(materials)
    auc = map_auc(v, mat)

    def name(i: int):
        return names[i] if names and i < len(names) else i

    def mean(i: int):
        sel = v[(mat == i) & np.isfinite(v)]
        return float(sel.mean()) if sel.size else None

    higher = None
    if np.isfinite(auc) and auc != 0.5:
        higher = name(1 if auc > 0.5 else 0)
    return {
        "auc": auc if np.isfinite(auc) else None,
        "higher": higher,
        "material0": name(0),
        "material1": name(1),
        "n0": int(((mat == 0) & np.isfinite(v)).sum()),
        "n1": int(((mat == 1) & np.isfinite(v)).sum()),
        "mean0": mean(0),
        "mean1": mean(1),
    }
