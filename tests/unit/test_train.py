"""afm train end to end at toy size: artifacts written, TorchScript equals the checkpoint;
training on a population of geometries (never the held-out family)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import torch

from afm_core.model import export
from afm_core.model import population as pop
from afm_core.model import train as train_module
from afm_core.model.data import window_noise
from afm_core.model.evaluate.conditions import ONE_GAP_RMS_NM
from afm_core.model.qrnn import QRNN, QRNNConfig
from afm_core.model.train import PRESETS, population_data, train, training_members


def test_toy_training_writes_a_loadable_artifact(tmp_path) -> None:
    p = dataclasses.replace(
        PRESETS["default"],
        model=QRNNConfig(hidden=12, layers=2, points=60),
        y_values=(0.0063,),
        omega_step=0.01,
        transient_periods=3,
        epochs=3,
        calibrate=False,
    )
    manifest = train(p, tmp_path, log=lambda line: None)
    for name in ("checkpoint.pt", "model.ts", "model.json", "loss.png", "metrics.json"):
        assert (tmp_path / name).stat().st_size > 0
    assert manifest["points_per_period"] == 60 and len(manifest["history"]["train"]) == 3
    assert json.loads((tmp_path / "model.json").read_text())["normalisation"]
    ckpt = torch.load(tmp_path / "checkpoint.pt")
    eager = QRNN(QRNNConfig.from_dict(ckpt["config"]))
    eager.load_state_dict(ckpt["state_dict"])
    eager.eval()
    scripted, meta = export.load(tmp_path / "model.ts")
    x = torch.from_numpy(np.random.default_rng(0).standard_normal((4, 60, 2)).astype(np.float32))
    with torch.no_grad():
        np.testing.assert_allclose(scripted(x)[0].numpy(), eager(x)[0].numpy(), atol=1e-6)
    assert meta["metrics"]["transient_persistence_nrmse"] > 0


def _tiny_population(n: int = 2) -> tuple:
    """A population preset of n geometries, each cut to 3 frequencies of its grid."""
    p = dataclasses.replace(
        PRESETS["default"],
        model=QRNNConfig(hidden=4, layers=1, points=60),
        population=n,
        transient_periods=3,
        holdout_every=3,
        epochs=1,
        calibrate=False,
    )
    members = [dataclasses.replace(m, omegas=m.omegas[:3]) for m in training_members(p)]
    return p, members


def test_population_windows_come_from_distinct_calibration_geometries() -> None:
    p, members = _tiny_population(2)
    assert training_members(p)[0].params == training_members(p)[0].params  # seeded
    # apart from what afm eval calibrates on (seed 0) and tests in family on (seed 1000)
    drawn = {m.params.K for m in members}
    for seed in (0, 1000):
        assert not drawn & {m.params.K for m in pop.sample(pop.CALIBRATION, 2, seed)}
    tr, va = population_data(p, members, lambda label, n: None)
    assert sorted(set(tr.sweep)) == [0, 1] and sorted(set(va.sweep)) == [0, 1]
    for i, m in enumerate(members):
        K2, K3 = m.params.K[1:]
        assert pop.CALIBRATION.K2[0] <= K2 <= pop.CALIBRATION.K2[1]
        assert pop.CALIBRATION.K3[0] <= K3 <= pop.CALIBRATION.K3[1]
        assert not pop.HELDOUT.K2[0] <= K2 <= pop.HELDOUT.K2[1]
        assert not pop.HELDOUT.K3[0] <= K3 <= pop.HELDOUT.K3[1]
        # its own grid: frequency 0 of it held out (both directions), 1 and 2 trained on
        assert set(va.omega[va.sweep == i]) == {m.omegas[0]}
        assert set(tr.omega[tr.sweep == i]) == set(m.omegas[1:])
        # 3 transient periods + 2 steady samples a step, forward and backward
        assert np.sum(tr.sweep == i) == 2 * 2 * 5 and np.sum(va.sweep == i) == 2 * 5
    # each member at its own noise level: a steady input differs from its noise-free
    # target (the same orbit) by u's noise after the featurizer's smoother
    for i, m in enumerate(members):
        s = (tr.sweep == i) & (tr.period == -1)
        measured = np.std(tr.x[s, : tr.y.shape[1], 0] - tr.y[s, :, 0])
        expected = window_noise(m.noise_percent / 100 * ONE_GAP_RMS_NM)[0]
        assert 0.85 < measured / expected < 1.15
    # the geometries differ: their steady orbits do
    steady = [tr.x[(tr.sweep == i) & (tr.period == -1)][0, :, 0] for i in (0, 1)]
    assert np.max(np.abs(steady[0] - steady[1])) > 0.1


def test_toy_population_training(tmp_path, monkeypatch) -> None:
    p, members = _tiny_population(2)
    monkeypatch.setattr(train_module, "training_members", lambda preset: members)
    p = dataclasses.replace(p, udot_weight=4.0)
    manifest = train(p, tmp_path, log=lambda line: None)
    assert manifest["training"]["train_windows"] == 2 * 2 * 2 * 5
    assert manifest["training"]["udot_weight"] == 4.0
    assert "2 geometries of calibration" in manifest["training"]["data"]
    assert np.isfinite(manifest["history"]["validation"][0])
    scripted, meta = export.load(tmp_path / "model.ts")
    assert meta["training"]["validation_windows"] == 2 * 2 * 5
    with torch.no_grad():
        assert scripted(torch.zeros(1, 60, 2))[0].shape == (1, 20, 2)
