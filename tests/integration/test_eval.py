"""``afm eval`` end to end on a small untrained model: the built-in conditions, the card,
the figures and the manifest update (the baselines must work whatever the model)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from afm_core.model import export
from afm_core.model.qrnn import QRNN, QRNNConfig
from afm_core.model.transforms import Normalisation


@pytest.mark.slow
def test_afm_eval_scores_the_baselines_and_updates_the_manifest(tmp_path) -> None:
    torch.manual_seed(0)
    model = QRNN(QRNNConfig(hidden=8, layers=2, points=300)).eval()
    manifest = {
        "points_per_period": 300,
        "channels": ["u_nm", "udot_nm_per_s"],
        "normalisation": Normalisation((0.0, 0.0), (5.0, 5e6)).to_dict(),
        "output_normalisation": Normalisation((0.0, 0.0), (1.0, 1e6)).to_dict(),
        "target": "residual",
    }
    path = tmp_path / "toy.ts"
    export.save(model, path, manifest)
    env = {**os.environ, "AFM_CACHE": str(tmp_path / "cache")}
    out = tmp_path / "eval"
    cmd = [sys.executable, "-m", "services.cli", "eval", str(path), "--out", str(out)]
    cmd += ["--noise", "0.5", "--k", "2", "--update-manifest", "-q"]
    subprocess.run(cmd, check=True, env=env, capture_output=True, timeout=600)

    result = json.loads((out / "eval.json").read_text())
    assert "RMS(q3)/RMS(q1) >= 0.002" in result["rule"]
    flags = result["aggregate"]["flags"]["noise0.5_k1_cal-geometries"]
    assert set(flags) == {"d1_heldout", "d2", "d1_other_y"}
    # the fine sweep across 17:1 gives mode 3 enough positive steps to score
    assert flags["d2"]["3"]["harmonic"]["positives"]["mean"] >= 20
    assert flags["d1_heldout"]["2"]["harmonic"]["auc"]["mean"] > 0.9
    assert {r["condition"] for r in result["card"]["rows"]} == set(flags)
    assert {r["lever"] for r in result["ablation"]} == {"feature", "calibration", "periods"}
    for name in ("card.md", "phase_plane.png", "hidden_map.png", "flags_vs_truth.png"):
        assert (out / name).stat().st_size > 0
    forecast = result["aggregate"]["forecast"]["noise0.5_d2"]["1_ahead"]
    assert forecast["transient_persistence_nrmse"]["mean"] > 0
    written = json.loads(export.manifest_path(path).read_text())
    assert set(written["flags"]["default_source"]) == {"2", "3"}
    assert written["card"]["rule"] == result["rule"]
