"""Mode flags: features, metrics, probes and their manifest round trip; the predictor."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from afm_core.model import export
from afm_core.model import flags as fl
from afm_core.model.predictor import ModelMismatch, Predictor
from afm_core.model.qrnn import QRNN, QRNNConfig
from afm_core.model.transforms import Normalisation, fundamental


def test_auc_against_a_direct_count() -> None:
    rng = np.random.default_rng(0)
    score = np.round(rng.standard_normal(200), 1)  # ties on purpose
    label = rng.random(200) < 0.3
    pos, neg = score[label], score[~label]
    direct = np.mean((pos[:, None] > neg[None]) + 0.5 * (pos[:, None] == neg[None]))
    assert fl.auc(score, label) == pytest.approx(direct)
    assert fl.auc(-score, label) == pytest.approx(1 - direct)
    assert np.isnan(fl.auc(score, np.zeros(200, bool)))


def test_f1_and_the_all_positive_reference() -> None:
    label = np.array([1, 1, 0, 0, 0, 0, 0, 0], bool)
    s = fl.scores(np.linspace(1, 0, 8), np.array([1, 0, 1, 0, 0, 0, 0, 0], bool), label)
    assert s["f1"] == pytest.approx(0.5)
    assert s["f1_all_positive"] == pytest.approx(2 * 2 / (8 + 2))
    assert s["positives"] == 2 and s["auc"] == 1.0


def test_harmonic_features_read_the_amplitude_of_each_order() -> None:
    n = 300
    t = 2 * np.pi * np.arange(n) / n
    u = 3.0 * np.sin(t) + 0.02 * np.cos(6 * t + 0.3) + 0.004 * np.sin(17 * t)
    du = 7.0 * np.cos(t) + 0.5 * np.sin(17 * t + 1.0)
    x = np.stack([u, du], axis=-1)[None]
    amp = 10 ** fl.harmonic_features(fl.harmonic_coefficients(x))[0]
    np.testing.assert_allclose(amp, [0.02, 0.004, 0.0, 0.5], atol=1e-6)  # float32 DFT


def test_coherent_average_over_periods_lowers_the_noise_floor() -> None:
    rng = np.random.default_rng(1)
    n, k = 300, 16
    t = 2 * np.pi * np.arange(n) / n
    clean = np.stack([np.sin(t) + 1e-3 * np.sin(17 * t), np.cos(t)], axis=-1)
    runs = clean[None, None] + 0.05 * rng.standard_normal((200, k, n, 2))
    one = 10 ** fl.run_features(runs[:, :1], np.zeros((200, 1, n, 1)))["harmonic"][:, 1]
    many = 10 ** fl.run_features(runs, np.zeros((200, k, n, 1)))["harmonic"][:, 1]
    # the 17th harmonic (1e-3) sits below one period's floor (~0.05 * sqrt(pi / n))
    assert np.median(np.abs(one - 1e-3)) > 2 * np.median(np.abs(many - 1e-3))


def _separable(rng, n=400):
    label = rng.random((n, 2)) < 0.3
    qrnn = rng.standard_normal((n, 10))
    qrnn[:, 3] += 2.5 * label[:, 0]  # unit 3 carries mode 2
    qrnn[:, 7] -= 2.5 * label[:, 1]  # unit 7, inverted, carries mode 3
    harm = rng.standard_normal((n, 4)) + 1.0 * label.repeat(2, axis=1)
    ptp = rng.standard_normal((n, 1))  # knows nothing
    return {"qrnn": qrnn, "qrnn_mean": qrnn, "harmonic": harm, "ptp": ptp}, label


def test_probes_find_the_informative_unit_and_the_control_finds_nothing() -> None:
    rng = np.random.default_rng(2)
    feats, label = _separable(rng)
    fset = fl.calibrate(feats, label, rule="test rule")
    assert fset.probes[2]["qrnn_unit"].columns == [3]
    assert fset.probes[3]["qrnn_unit"].columns == [7]
    assert fset.selected_units(2)[0] == 3
    test, tlabel = _separable(np.random.default_rng(3))
    probs, flags = fset.probabilities(test), None
    flags = fset.flags(probs)
    for i, mode in enumerate(fl.MODES):
        q = fl.scores(probs[mode]["qrnn"], flags[mode]["qrnn"], tlabel[:, i])
        c = fl.scores(probs[mode]["ptp"], flags[mode]["ptp"], tlabel[:, i])
        assert q["auc"] > 0.9 and q["f1"] > 0.75
        assert 0.35 < c["auc"] < 0.65


def test_flag_set_survives_the_manifest() -> None:
    feats, label = _separable(np.random.default_rng(4))
    fset = fl.calibrate(feats, label, rule="r", k_periods=3, calibration_data="synthetic")
    back = fl.FlagSet.from_dict(json.loads(json.dumps(fset.to_dict())))
    assert (
        back.rule == "r" and back.k_periods == 3 and back.default_source == {2: "qrnn", 3: "qrnn"}
    )
    a, b = fset.probabilities(feats), back.probabilities(feats)
    for mode in fl.MODES:
        for src in fl.SOURCES:
            np.testing.assert_allclose(a[mode][src], b[mode][src])


def test_calibration_refuses_one_class() -> None:
    feats, label = _separable(np.random.default_rng(5))
    with pytest.raises(ValueError, match="both classes"):
        fl.fit_probe("harmonic", feats, np.zeros(len(label), bool))


@pytest.fixture
def artifact(tmp_path):
    torch.manual_seed(0)
    model = QRNN(QRNNConfig(hidden=8, layers=2, points=30)).eval()
    manifest = {
        "points_per_period": 30,
        "channels": ["u_nm", "udot_nm_per_s"],
        "normalisation": Normalisation((1.0, 0.0), (5.0, 2e6)).to_dict(),
        "output_normalisation": Normalisation((0.0, 0.0), (0.5, 1e5)).to_dict(),
        "target": "residual",
    }
    export.save(model, tmp_path / "m.ts", manifest)
    return model, tmp_path / "m.ts"


def test_predictor_undoes_the_training_transforms(artifact) -> None:
    model, path = artifact
    pred = Predictor.load(path)
    rng = np.random.default_rng(6)
    x = (rng.standard_normal((3, 30, 2)) * [5.0, 2e6]).astype(np.float32)
    step = pred(x)
    fit = fundamental(x)
    xin = ((x - fit - [1.0, 0.0]) / [5.0, 2e6]).astype(np.float32)
    with torch.no_grad():
        y, cells, _ = model(torch.from_numpy(xin))
    want = y.numpy() * [0.5, 1e5] + fit[:, :10]
    np.testing.assert_allclose(step.forecast, want, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(step.cells[..., 8:], cells[-1].numpy(), atol=1e-6)
    assert step.cells.shape == (3, 30, 16)  # both layers' units side by side
    assert pred.next_period(x, 2).shape == (3, 60, 2)


def test_predictor_refuses_a_stream_it_was_not_trained_on(artifact) -> None:
    pred = Predictor.load(artifact[1])
    pred.check_stream(30, ["u_nm", "udot_nm_per_s"])
    with pytest.raises(ModelMismatch, match="reads 30 points"):
        pred.check_stream(300, ["u_nm", "udot_nm_per_s"])


def test_hidden_state_harmonics_are_order_major_per_unit() -> None:
    n = 300
    t = 2 * np.pi * np.arange(n) / n
    cells = np.zeros((1, n, 3))
    cells[0, :, 1] = 0.5 + 0.2 * np.cos(17 * t)  # unit 1 answers at the 17th harmonic
    cells[0, :, 2] = 0.1 * np.sin(6 * t)  # unit 2 at the 6th
    amp = 10 ** fl.window_features(np.zeros((1, n, 2)), cells)["qrnn"][0]
    np.testing.assert_allclose(amp, [0, 0, 0.1, 0, 0.2, 0], atol=1e-6)
