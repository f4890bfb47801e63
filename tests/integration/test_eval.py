"""``afm eval`` end to end on a small untrained model and a small population: the
summary block, the disjointness check, the card, the figures and the manifest update
(the baselines must work whatever the model)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from afm_core.model import export
from afm_core.model import flags as fl
from afm_core.model.qrnn import QRNN, QRNNConfig
from afm_core.model.transforms import Normalisation


@pytest.mark.slow
def test_afm_eval_writes_an_honest_summary_and_updates_the_manifest(tmp_path) -> None:
    torch.manual_seed(0)
    model = QRNN(QRNNConfig(hidden=8, layers=2, points=300)).eval()
    manifest = {
        "points_per_period": 300,
        "channels": ["u_nm", "udot_nm_per_s"],
        "normalisation": Normalisation((0.0, 0.0), (5.0, 5e6)).to_dict(),
        "output_normalisation": Normalisation((0.0, 0.0), (1.0, 1e6)).to_dict(),
        "target": "residual",
        "model": QRNNConfig(hidden=8, layers=2, points=300).to_dict(),
    }
    path = tmp_path / "toy.ts"
    export.save(model, path, manifest)
    env = {**os.environ, "AFM_CACHE": str(tmp_path / "cache")}
    out = tmp_path / "eval"
    cmd = [sys.executable, "-m", "services.cli", "eval", str(path), "--out", str(out)]
    cmd += ["--population", "3", "2", "2", "--transient", "6", "--update-manifest", "-q"]
    subprocess.run(cmd, check=True, env=env, capture_output=True, timeout=600)

    result = json.loads((out / "eval.json").read_text())
    s = result["summary"]
    assert "quasi-static" in result["rule"]  # the resonance rule, the default
    assert s["grids_disjoint"] is True and result["disjoint"]["disjoint"] is True
    assert s["noise_percent"] == 1.0 and "K3" in s["heldout"]
    for mode in ("mode2", "mode3"):
        for src in ("qrnn", "untrained", "harmonic", "logistic"):
            f1, (lo, hi) = s[mode][f"{src}_f1"], s[mode][f"{src}_f1_ci"]
            assert lo <= f1 <= hi
    # the held-out family switches both modes on; the matched filter sees them
    assert s["mode2"]["positives"] >= 20 and s["mode3"]["positives"] >= 5
    assert s["mode2"]["harmonic_auc"] > 0.9
    # calibration is cross-validated across geometries: out-of-fold, not in-sample
    oof = result["calibration"]["out_of_fold"]["2"]["qrnn"]
    assert oof["l2"] in (1.0, 10.0, 100.0, 1000.0, 10000.0)
    assert set(s["onset_latency_periods"]) >= {"qrnn", "harmonic"}
    assert s["onset_events"] > 0
    assert isinstance(s["forecast_skill_transient"], float)
    assert set(s["targets"]) == {
        "mode3_qrnn_beats_untrained_by_0.05",
        "mode2_qrnn_within_0.02_of_harmonic",
        "mode3_qrnn_within_0.02_of_harmonic",
        "forecast_skill_transient_above_0.3",
        "qrnn_onset_latency_at_most_harmonic",
    }
    for name in ("card.md", "phase_plane.png", "hidden_map.png", "flags_vs_truth.png"):
        assert (out / name).stat().st_size > 0
    written = json.loads(export.manifest_path(path).read_text())
    # the one probe set the service can compute, and the sources the held-out family chose
    assert all(set(p) == set(fl.SOURCES) for p in written["flags"]["probes"].values())
    assert written["flags"]["default_source"] == result["default_sources"]
    assert written["card"]["summary"]["grids_disjoint"] is True
    assert written["card"]["rule"] == result["rule"]
