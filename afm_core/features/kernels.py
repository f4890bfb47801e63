"""The per-sample arithmetic of the featurizer: compiled, one pass, no Python per period.

At 250 MS/s and 166 kHz there are 166 000 periods a second of about 1506 samples each.
Every sample goes once through :func:`period_scalars`, which accumulates it into one of
``n_bins`` equal phase bins of its period (a boxcar that also averages the noise) and
takes the period's scalars from those bins; only the thinned windows touch the samples
again.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from scipy.signal import savgol_coeffs


@nb.njit(cache=True, parallel=True, nogil=True)
def period_scalars(x, bounds, n_bins, harm_re, harm_im, amp, low, mean, harm):
    """Scalars of periods k = 0..P-1 spanning [bounds[k], bounds[k+1]) of x.

    x: float32 samples; bounds: float64[P + 1], fractional positions in x of drive
    phase 0. Sample i of period k has phase fraction (i - bounds[k]) / (bounds[k+1] -
    bounds[k]) and is averaged into one of n_bins phase bins. From the bin means:
    amp[k] = (max - min) / 2, low[k] = min; mean[k] is the mean of the samples;
    harm[k, j] = |sum_b means[b] (harm_re + i harm_im)[b, j]| (see harmonic_matrix).

    All in one compiled pass: a BLAS call between passes costs more than the pass, as
    BLAS worker threads spin on the cores this kernel runs on.
    """
    n_h = harm_re.shape[1]
    for k in nb.prange(bounds.shape[0] - 1):
        means = np.empty(n_bins)
        b0 = bounds[k]
        width = (bounds[k + 1] - b0) / n_bins
        total = 0.0
        hi = -np.inf
        lo = np.inf
        i0 = math.ceil(b0)
        start = i0
        for b in range(n_bins):
            # the samples whose phase falls in bin b: a contiguous run, summed as such
            stop = math.ceil(b0 + (b + 1) * width)
            acc = 0.0
            for i in range(start, stop):
                acc += x[i]
            total += acc
            v = acc / (stop - start) if stop > start else 0.0
            means[b] = v
            hi = max(hi, v)
            lo = min(lo, v)
            start = stop
        i1 = start
        amp[k] = 0.5 * (hi - lo)
        low[k] = lo
        mean[k] = total / max(i1 - i0, 1)
        for j in range(n_h):
            re = 0.0
            im = 0.0
            for b in range(n_bins):
                re += means[b] * harm_re[b, j]
                im += means[b] * harm_im[b, j]
            harm[k, j] = math.sqrt(re * re + im * im)


@nb.njit(cache=True, parallel=True, nogil=True)
def counts_to_nm(counts, scale, limit, out):
    """out = counts * scale (float32), in parallel; returns how many counts lie outside
    [-limit, limit) (an ADC cannot produce them)."""
    bad = 0
    for i in nb.prange(counts.shape[0]):
        c = counts[i]
        if c < -limit or c >= limit:
            bad += 1
        out[i] = c * scale
    return bad


@nb.njit(cache=True, nogil=True)
def upward_crossings(x, level, hysteresis, armed, out):
    """Upward crossings of ``level`` with a Schmitt trigger of +-hysteresis.

    A crossing counts only after the signal has been below level - hysteresis (armed)
    and then rises above level + hysteresis; its position is where the straight line
    between the two samples around ``level`` crosses it. Returns (count written to out,
    armed state at the end) so a stream can continue in the next chunk.
    """
    n = 0
    lo = level - hysteresis
    hi = level + hysteresis
    last_below = -1
    for i in range(x.shape[0]):
        v = x[i]
        if v < level:
            last_below = i
        if v < lo:
            armed = True
        elif armed and v > hi:
            armed = False
            j = last_below
            if j >= 0 and j + 1 < x.shape[0] and n < out.shape[0]:
                a, b = x[j], x[j + 1]
                out[n] = j + (level - a) / (b - a) if b != a else j
                n += 1
    return n, armed


class Derivative:
    """Savitzky-Golay smoothing and first derivative at the sample rate.

    Order 5 over 31 samples: at 250 MS/s and 166 kHz (1506 samples a period) the
    derivative's error is 2.6e-5 of a 17th harmonic's and 7.5e-4 of a 30th's, and it
    passes 0.089 of the per-sample noise (a central difference passes 0.71).
    """

    def __init__(self, window: int = 31, order: int = 5) -> None:
        if window % 2 == 0 or window <= order:
            raise ValueError(f"savgol window must be odd and above the order, got {window}")
        self.window, self.order = window, order
        self.half = window // 2
        self._smooth = savgol_coeffs(window, order, deriv=0, use="conv")
        self._deriv = savgol_coeffs(window, order, deriv=1, use="conv")

    def describe(self) -> str:
        return (
            f"savgol(window={self.window}, order={self.order}) at the sample rate, "
            "then linear interpolation to the window's phases"
        )

    def window_at(self, x: np.ndarray, b0: float, b1: float, n: int, fs: float) -> np.ndarray:
        """u (nm) and du/dt (nm/s) at phases j/n of the period [b0, b1) of x: float32[2, n].

        x must hold ``half + 1`` samples before b0 and after b1.
        """
        i0 = math.floor(b0) - 1
        i1 = math.ceil(b1) + 1
        seg = x[i0 - self.half : i1 + self.half + 1].astype(np.float64)
        u = np.convolve(seg, self._smooth, mode="valid")  # samples i0 .. i1
        du = np.convolve(seg, self._deriv, mode="valid") * fs
        pos = b0 + (b1 - b0) * np.arange(n) / n - i0
        grid = np.arange(u.shape[0])
        out = np.empty((2, n), dtype=np.float32)
        out[0] = np.interp(pos, grid, u)
        out[1] = np.interp(pos, grid, du)
        return out


def harmonic_matrix(n_bins: int, orders: list[int]) -> np.ndarray:
    """complex128[n_bins, len(orders)]: bin means @ M = complex amplitude of each order.

    Includes the correction for the boxcar of each bin (sinc(n / n_bins)), so a pure
    cosine of amplitude A at order n gives |c| = A.
    """
    theta = 2 * np.pi * (np.arange(n_bins) + 0.5) / n_bins
    out = np.empty((n_bins, len(orders)), dtype=np.complex128)
    for j, n in enumerate(orders):
        if not 0 < 2 * n < n_bins:
            raise ValueError(f"harmonic order {n} needs more than {2 * n} bins, have {n_bins}")
        boxcar = np.sinc(n / n_bins)
        out[:, j] = 2.0 / n_bins * np.exp(-1j * n * theta) / boxcar
    return out
