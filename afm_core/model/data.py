"""Training and evaluation windows from simulated sweeps, shaped like the live stream.

The featurizer publishes, per analysed period, u (nm) and u-dot (nm/s) at N drive
phases starting at drive phase 0. The simulator gives the same quantities exactly:
u = (q1 + q2 + q3) * gap_nm and u-dot = d/dtau(...) * gap_nm * omega0. Photodetector
noise reaches the featurizer's windows through its Savitzky-Golay filter, so noise is
made here the same way (:func:`featurizer_noise`: white noise at the sample rate through
the featurizer's own filters), not as white noise on the window.

A sequence per sweep step: the K transient periods recorded after the frequency step,
then the steady orbit (which repeats exactly: forecasting it is trivial, the transients
are what teach a forecaster). A sample is one period in and the first ``horizon``
points of the next period out (the paper's Appendix A.2: 1500 in, 500 out).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from afm_core.sim.sweep import SweepResult
from afm_core.sim.truth import TruthRule, default_rule


@dataclass
class Windows:
    """M samples: x float32[M, N, 2] (u nm, u-dot nm/s), y float32[M, H, 2], and per sample
    its step, the period index within the step (-1: steady), Omega and the truth."""

    x: np.ndarray
    y: np.ndarray
    step: np.ndarray  # int32[M]
    period: np.ndarray  # int32[M]: 0.. for transient periods, -1 for the steady orbit
    omega: np.ndarray  # float64[M]
    ratio: np.ndarray  # float64[M, 2]: RMS(q2)/RMS(q1), RMS(q3)/RMS(q1) of the step
    active: np.ndarray  # bool[M, 2]: modes 2 and 3 active under the rule
    sweep: np.ndarray  # int32[M]: which sweep (geometry) of a training set it came from

    def __len__(self) -> int:
        return int(self.x.shape[0])

    def subset(self, mask: np.ndarray) -> Windows:
        return Windows(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))

    @staticmethod
    def concat(parts: list[Windows]) -> Windows:
        return Windows(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in Windows.__dataclass_fields__)
        )


def window_noise(noise_rms_nm: float, sample_rate_hz: float = 250e6) -> tuple[float, float]:
    """(sigma of u, sigma of u-dot) in a featurizer window, for white photodetector noise
    of ``noise_rms_nm`` per sample: the Savitzky-Golay filters' noise gains."""
    from afm_core.features.kernels import Derivative

    d = Derivative()
    return (
        noise_rms_nm * float(np.sqrt(np.sum(d._smooth**2))),
        noise_rms_nm * sample_rate_hz * float(np.sqrt(np.sum(d._deriv**2))),
    )


def featurizer_noise(
    shape: tuple[int, ...],
    noise_rms_nm: float,
    rng: np.random.Generator,
    samples_per_period: float = 250e6 / 166e3,
    sample_rate_hz: float = 250e6,
    block: int = 2048,
) -> np.ndarray:
    """float32 (*shape, 2): the noise a featurizer window carries, made the way the
    featurizer makes windows: white noise at the sample rate through its
    Savitzky-Golay smoother and derivative, linearly interpolated at N drive phases
    (shape[-1] = N). Not white on the window: the derivative's noise rises with
    frequency (at the 6th harmonic it is 5x below a white noise of the same RMS, at the
    17th 2.2x), and neighbouring points are correlated.
    """
    from scipy.signal import oaconvolve

    from afm_core.features.kernels import Derivative

    d = Derivative()
    *lead, n = shape
    m = int(np.prod(lead)) if lead else 1
    length = int(np.ceil(samples_per_period)) + 2 * d.half + 4
    pos = 1 + samples_per_period * np.arange(n) / n
    i0 = np.floor(pos).astype(int)
    frac = (pos - i0).astype(np.float32)
    out = np.empty((m, n, 2), np.float32)
    for a in range(0, m, block):
        b = min(a + block, m)
        w = rng.standard_normal((b - a, length)).astype(np.float32) * np.float32(noise_rms_nm)
        for c, taps, gain in ((0, d._smooth, 1.0), (1, d._deriv, sample_rate_hz)):
            y = oaconvolve(w, taps[None].astype(np.float32), mode="valid", axes=1) * gain
            out[a:b, :, c] = y[:, i0] * (1 - frac) + y[:, i0 + 1] * frac
    return out.reshape(*lead, n, 2)


def channels(q: np.ndarray, qdot: np.ndarray, gap_nm: float, omega0: float) -> np.ndarray:
    """u (nm) and u-dot (nm/s) from modal coordinates [..., 3, N]: float32[..., N, 2]."""
    u = q.sum(axis=-2) * gap_nm
    du = qdot.sum(axis=-2) * gap_nm * omega0
    return np.stack([u, du], axis=-1).astype(np.float32)


def from_sweep(
    r: SweepResult,
    horizon: int | None = None,
    steady_samples: int = 1,
    noise_rms_nm: float = 0.0,
    rng: np.random.Generator | None = None,
    rule: TruthRule | None = None,
    noisy_targets: bool = True,
    sweep_index: int = 0,
) -> Windows:
    """Samples of every step of ``r``: its transient periods (if recorded) in order, then
    ``steady_samples`` copies of the steady orbit (each with its own noise).

    noisy_targets False: noise on the inputs only, the targets are the noise-free next
    period (the simulator knows it): a forecaster trained so learns the signal, and the
    noise no longer dominates its loss. sweep_index labels every sample (``Windows.sweep``)
    so that samples of several sweeps stay traceable after :meth:`Windows.concat`."""
    rule = rule or default_rule()
    rng = rng or np.random.default_rng(0)
    params = r.params
    n = r.points_per_period
    horizon = horizon or n // 3
    omega0 = params.omega0_rad_s
    steady = channels(r.q, r.qdot, params.gap_nm, omega0)  # (S, N, 2)
    K = r.transient_q.shape[1]
    trans = channels(r.transient_q, r.transient_qdot, params.gap_nm, omega0)  # (S, K, N, 2)
    # a step's periods in order: K transient ones, then the steady orbit for the target
    seq = np.concatenate([trans, np.repeat(steady[:, None], steady_samples + 1, axis=1)], axis=1)
    x = seq[:, :-1]  # (S, K + steady_samples, N, 2)
    y = seq[:, 1:, :horizon]
    S, P = x.shape[:2]
    period = np.tile(np.r_[np.arange(K), -np.ones(steady_samples, int)], S).astype(np.int32)
    step = np.repeat(np.arange(S, dtype=np.int32), P)
    x = x.reshape(S * P, n, 2).copy()
    y = y.reshape(S * P, horizon, 2).copy()
    if noise_rms_nm > 0:
        x += featurizer_noise(x.shape[:-1], noise_rms_nm, rng)
        if noisy_targets:
            y += featurizer_noise((*y.shape[:-2], n), noise_rms_nm, rng)[:, :horizon]
    ratio = np.stack([r.ratio(2), r.ratio(3)], axis=1)[step]
    return Windows(
        x=x,
        y=y,
        step=step,
        period=period,
        omega=r.omega[step],
        ratio=ratio,
        active=rule.active_steps(r)[step],
        sweep=np.full(S * P, sweep_index, np.int32),
    )
