"""Training windows from sweeps: the live stream's units and layout, transients first."""

from __future__ import annotations

import numpy as np
import pytest

from afm_core.model.data import from_sweep, window_noise
from afm_core.model.transforms import Normalisation
from afm_core.sim.params import preset
from afm_core.sim.sweep import run_sweep, sweep_omegas


@pytest.fixture(scope="module")
def sweep():
    return run_sweep(
        preset("dataset1"), sweep_omegas(1.0, 1.02, 0.005), "forward", 120, transient_periods=4
    )


def test_layout_and_targets(sweep) -> None:
    w = from_sweep(sweep, steady_samples=2)
    S = sweep.n_steps
    assert w.x.shape == (S * 6, 120, 2) and w.y.shape == (S * 6, 40, 2)
    assert list(w.period[:6]) == [0, 1, 2, 3, -1, -1]
    # the target of transient period k is the start of period k + 1
    np.testing.assert_array_equal(w.y[0], w.x[1, :40])
    # the last transient period's target is the steady orbit; steady targets repeat it
    np.testing.assert_array_equal(w.y[3], w.x[4, :40])
    np.testing.assert_array_equal(w.y[4], w.x[4, :40])
    np.testing.assert_allclose(w.x[4, :, 0], sweep.u[0] * 10.0, rtol=1e-6)
    assert np.all(w.step[:6] == 0) and np.all(w.omega[:6] == sweep.omega[0])


def test_udot_is_the_time_derivative_of_u_in_nm_per_s(sweep) -> None:
    w = from_sweep(sweep)
    x = w.x[w.period == -1][0].astype(float)
    f = sweep.drive_frequency_hz[0]
    n = x.shape[0]
    spectrum = np.fft.rfft(x[:, 0])
    k = np.fft.rfftfreq(n, d=1 / n)
    du = np.fft.irfft(spectrum * 2j * np.pi * k * f, n)  # spectral derivative, nm/s
    np.testing.assert_allclose(x[:, 1], du, atol=2e-3 * np.abs(du).max())


def test_noise_through_the_featurizers_filter(sweep) -> None:
    su, sdu = window_noise(0.07)
    assert 0 < su < 0.07 and sdu > 0
    clean = from_sweep(sweep)
    noisy = from_sweep(sweep, noise_rms_nm=0.07, rng=np.random.default_rng(3))
    d = (noisy.x - clean.x).reshape(-1, 2)
    assert d[:, 0].std() == pytest.approx(su, rel=0.05)
    assert d[:, 1].std() == pytest.approx(sdu, rel=0.05)
    norm = Normalisation.fit(noisy.x)
    z = norm.apply(noisy.x).reshape(-1, 2)
    assert abs(z[:, 0].mean()) < 1e-3 and z.std(axis=0) == pytest.approx([1, 1], rel=1e-3)


def test_window_noise_has_the_spectrum_of_the_featurizers_own_windows() -> None:
    """The generator against the featurizer's reference path (Derivative.window_at) on
    white noise: the same RMS at harmonics 6 and 17 of u and u-dot, where the noise of
    u-dot is far below a white noise of the same RMS (what the generator is for)."""
    from afm_core.features.kernels import Derivative
    from afm_core.model.data import featurizer_noise
    from afm_core.model.flags import harmonic_coefficients

    rng = np.random.default_rng(4)
    fs, spp, n, m = 250e6, 250e6 / 166e3, 300, 1500
    gen = featurizer_noise((m, n), 1.0, rng, samples_per_period=spp)
    d = Derivative()
    white = rng.standard_normal(int((m + 2) * spp))
    ref = np.stack([d.window_at(white, (i + 1) * spp, (i + 2) * spp, n, fs).T for i in range(m)])
    rms = [np.sqrt(np.mean(np.abs(harmonic_coefficients(x)) ** 2, axis=0)) for x in (gen, ref)]
    np.testing.assert_allclose(rms[0], rms[1], rtol=0.1)
    flat = 2 / np.sqrt(n) * ref[..., 1].std()  # a white noise's RMS at any harmonic
    assert rms[1][2] < flat / 4 and rms[1][3] < flat / 1.8


def test_fundamental_fit_takes_exactly_the_drive_frequency_out() -> None:
    from afm_core.model.transforms import fundamental

    n = 300
    th = 2 * np.pi * np.arange(n) / n
    base = 2.0 + 3.0 * np.cos(th) - 1.5 * np.sin(th)
    sixth = 0.1 * np.cos(6 * th + 0.4)
    x = np.stack([base + sixth, 10 * (base + sixth)], axis=-1)[None].astype(np.float32)
    fit = fundamental(x)
    np.testing.assert_allclose(fit[0, :, 0], base, atol=1e-5)
    np.testing.assert_allclose((x - fit)[0, :, 0], sixth, atol=1e-5)  # the warping is left
