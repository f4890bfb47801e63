"""A synthetic 4 x 3 scan made in memory, what the tests of the maps (afm report's and
the live bridge's) feed: a Truth at every pixel's start in raster order, one drive change
a quarter of the way into DRIVE, and PERIODS periods in every pixel but EMPTY whose
amplitude and 6th harmonic say which pixel and material they are from."""

from __future__ import annotations

import numpy as np

from afm_core import messages as m

NX, NY = 4, 3
L = 10_000  # samples a pixel
PERIODS = 10  # periods a pixel, 1000 samples apart
EMPTY = (1, 1)  # the pixel without periods
DRIVE = (0, 1)  # the pixel whose drive changes a quarter of the way in: 170 kHz, mode 2


def env(run: str = "scan1", seq: int = 0, t0: int = 10**18) -> dict:
    return dict(instrument="sim0", run_id=run, seq=seq, t_ns=t0 + seq)


def truth(
    first: int,
    n: int,
    x: int = -1,
    y: int = -1,
    cause: str = "pixel",
    f_hz: float = 160e3,
    mode2: bool = False,
    run: str = "scan1",
    seq: int = 0,
    *,
    materials: tuple[str, str] = ("stiff", "soft"),
    t0: int = 10**18,
) -> m.Truth:
    """A truth of pixel (x, y) (-1: no scan); material 1 on the right half."""
    return m.Truth.make(
        **env(run, seq, t0),
        step=seq,
        direction=1,
        repeat=0,
        first_sample=first,
        n_samples=n,
        drive_frequency_hz=f_hz,
        omega=1.0,
        rms_q_nm=[1.0, 0.1, 0.01],
        ratio_q2=0.1,
        ratio_q3=0.01,
        amplitude_nm=10.0,
        min_gap_nm=0.5,
        indentation_nm=0.0,
        period=1,
        mode2_active=mode2,
        mode3_active=False,
        rule="r",
        cause=cause,
        pixel_x=x,
        pixel_y=y,
        material=materials[x >= 2] if x >= 0 else "",
    )


def scan_truths(run: str = "scan1", **kw) -> list[m.Truth]:
    """A truth at every pixel's start, raster order; one drive change in DRIVE."""
    out = []
    for y in range(NY):
        for x in range(NX):
            first = (y * NX + x) * L
            out.append(truth(first, L, x, y, run=run, seq=len(out), **kw))
            if (x, y) == DRIVE:
                q = L // 4
                out.append(truth(first + q, L - q, x, y, "drive", 170e3, True, run, len(out), **kw))
    return out


def amplitude_of(x: int, y: int) -> float:
    return 10.0 + y * NX + x


def h6_of(x: int, y: int) -> float:
    return 0.5 if x >= 2 else 0.1  # material 1 reads higher


def periods(
    pixels=None,
    run: str = "scan1",
    orders=(1, 2, 6, 17),
    sample_rate_hz: float = 25e6,
    t0: int = 10**18,
) -> tuple[m.PeriodScalars, dict[str, np.ndarray]]:
    """PERIODS periods in each of ``pixels`` (default: every pixel but EMPTY), amplitude
    and 6th harmonic by pixel: (message, arrays)."""
    if pixels is None:
        pixels = [(x, y) for y in range(NY) for x in range(NX) if (x, y) != EMPTY]
    start, amp, h6 = [], [], []
    for x, y in pixels:
        for k in range(PERIODS):
            start.append((y * NX + x) * L + 1000 * k + 0.25)
            amp.append(amplitude_of(x, y) + (k - 4.5) * 0.1)  # mean: amplitude_of
            h6.append(h6_of(x, y))
    n = len(start)
    h = np.zeros((n, len(orders)), np.float32)
    for j, o in enumerate(orders):
        h[:, j] = h6 if o == 6 else {1: 5.0, 2: 0.3, 17: 0.02}[o]
    msg = m.PeriodScalars.make(
        **env(run, 0, t0),
        source_seq=0,
        n_periods=n,
        sample_rate_hz=sample_rate_hz,
        harmonic_orders=list(orders),
        cut="drive_phase",
    )
    f32 = np.zeros(n, np.float32)
    return msg, {
        "period_index": np.arange(n),
        "start_sample": np.array(start),
        "drive_frequency_hz": np.full(n, 160e3),
        "amplitude_nm": np.array(amp, np.float32),
        "min_deflection_nm": f32,
        "mean_deflection_nm": f32,
        "harmonics_nm": h,
    }
