"""afm train end to end at toy size: artifacts written, TorchScript equals the checkpoint."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import torch

from afm_core.model import export
from afm_core.model.qrnn import QRNN, QRNNConfig
from afm_core.model.train import PRESETS, train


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
