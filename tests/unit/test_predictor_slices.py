"""The predictor cuts large batches along time (cheaper: the layers' buffers stay in
cache); its cells, forecasts and state are those of one call. On the machine this was
built on they agree bit for bit (MKL computes a row of a product the same way whatever
the rows beside it); the test allows the last float32 digits a BLAS that blocks rows
differently would change (1e-6 of the values' scale), which no flag threshold sees."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from afm_core.model import export
from afm_core.model.predictor import DEFAULT_MODEL, Predictor
from afm_core.model.qrnn import QRNN, QRNNConfig

POINTS = 300


def windows(batch: int, seed: int = 0) -> np.ndarray:
    """float32 (B, N, 2): cosines with 6th and 17th harmonics and noise, u in nm and
    u-dot in nm/s at 166 kHz, the scales the featurizer gives."""
    rng = np.random.default_rng(seed)
    theta = 2 * np.pi * np.arange(POINTS) / POINTS
    a = rng.uniform(0.5, 1.5, (batch, 3, 1))
    u = a[:, 0] * 10 * np.cos(theta) + a[:, 1] * np.cos(6 * theta) + a[:, 2] * np.cos(17 * theta)
    u = u + rng.normal(0, 0.05, u.shape)
    du = np.gradient(u, axis=1) * POINTS * 166e3
    return np.stack([u, du], axis=2).astype(np.float32)


def whole(pred: Predictor, monkeypatch) -> Predictor:
    """The same network, every window in one call."""
    one = Predictor(pred.module, pred.manifest)
    monkeypatch.setattr(one, "_span", lambda batch, steps: steps)
    return one


def _close(a, b) -> None:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = max(float(np.abs(b).max()), 1e-30)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-6 * scale)


def assert_same(pred: Predictor, one: Predictor, x: np.ndarray) -> None:
    a, b = pred(x), one(x)
    _close(a.cells, b.cells)
    _close(a.forecast, b.forecast)
    for s, t in zip(a.state, b.state, strict=True):
        _close(s.numpy(), t.numpy())
    _close(pred.next_period(x), one.next_period(x))


def test_a_looped_network_is_cut_along_time_and_gives_one_call(tmp_path, monkeypatch) -> None:
    torch.manual_seed(0)
    cfg = QRNNConfig(hidden=16, layers=2, points=POINTS, pool_block=0)
    manifest = {
        "points_per_period": POINTS,
        "channels": ["u_nm", "udot_nm_per_s"],
        "normalisation": {"offset": [0.0, 0.0], "scale": [10.0, 1.0e7]},
        "target": "residual",
        "model": cfg.to_dict(),
    }
    export.save(QRNN(cfg), tmp_path / "model.ts", manifest)
    pred = Predictor.load(tmp_path / "model.ts")
    # 32 x 300 rows: ten slices of 30 steps; 3 x 300: a whole window (300 // 30 = 10 is
    # the most slices, 900 rows the fewest: one)
    assert [pred._span(b, POINTS) for b in (32, 5, 3, 1000)] == [30, 150, 300, 30]
    assert pred._span(32, 0) == 1
    one = whole(pred, monkeypatch)
    for batch in (32, 5, 1):
        assert_same(pred, one, windows(batch, batch))


def test_a_network_that_scans_in_blocks_is_never_cut(tmp_path) -> None:
    """The chunked scan's blocks follow the window's length: cutting it would change
    the last bits, so below 1024 batch x hidden (and without a config) one call."""
    torch.manual_seed(0)
    cfg = QRNNConfig(hidden=16, layers=2, points=POINTS)
    manifest = {
        "points_per_period": POINTS,
        "channels": ["u_nm", "udot_nm_per_s"],
        "normalisation": {"offset": [0.0, 0.0], "scale": [10.0, 1.0e7]},
        "model": cfg.to_dict(),
    }
    export.save(QRNN(cfg), tmp_path / "model.ts", manifest)
    pred = Predictor.load(tmp_path / "model.ts")
    assert pred._span(32, POINTS) == POINTS  # 32 x 16 = 512 < 1024
    assert pred._span(64, POINTS) == 30  # 64 x 16: the loop
    del pred.manifest["model"]
    assert pred._span(64, POINTS) == POINTS


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="the shipped model is not in the tree")
def test_the_shipped_model_in_slices_is_one_call(monkeypatch) -> None:
    pred = Predictor.load()
    assert pred._span(32, pred.points) < pred.points  # the live batch is cut
    one = whole(pred, monkeypatch)
    for batch in (32, 17):
        assert_same(pred, one, windows(batch, batch))
