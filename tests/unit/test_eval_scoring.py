"""The parts of the evaluation that keep it honest: cross-validated probes that do not
separate noise perfectly, bootstrap intervals, the debounce of the onset latency, the
untrained twin, the logistic baseline's features, the targets."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from afm_core.model import flags as fl
from afm_core.model.evaluate import baselines, dynamics, model_card, probes, scoring


def test_cross_validated_probe_does_not_flatter_more_features_than_windows() -> None:
    """384 noise features, 120 windows in 6 groups, labels unrelated to the features: the
    in-sample probe separates them perfectly, the out-of-fold F1 does not."""
    rng = np.random.default_rng(0)
    feats = {"qrnn": rng.standard_normal((120, 384))}
    label = rng.random(120) < 0.3
    groups = np.repeat(np.arange(6), 20)
    in_sample = fl.fit_probe("qrnn", feats, label)
    assert in_sample.calibration["f1"] == 1.0
    probe = probes.cv_probe("qrnn", feats, label, groups, (1.0, 100.0))
    assert probe.calibration["f1"] < 0.75
    assert probe.calibration["method"] == "leave-one-geometry-out"


def test_cross_validated_probe_keeps_a_real_signal() -> None:
    rng = np.random.default_rng(1)
    label = rng.random(200) < 0.3
    feats = {"harmonic": rng.standard_normal((200, 4)) + 3 * label[:, None]}
    probe = probes.cv_probe("harmonic", feats, label, np.repeat(np.arange(5), 40))
    assert probe.calibration["f1"] > 0.9


def _fset(source: str, prob_of: np.ndarray) -> fl.FlagSet:
    """A flag set whose probe returns the feature itself (p = sigmoid(logit(f)))."""
    p = fl.Probe(source, None, np.zeros(1), np.ones(1), np.ones(1), 0.0, 0.5)
    return fl.FlagSet({m: {source: p} for m in fl.MODES}, dict.fromkeys(fl.MODES, source), "r")


def test_bootstrap_interval_brackets_the_f1_and_is_tight_only_when_perfect() -> None:
    rng = np.random.default_rng(2)
    label = np.r_[np.ones(40, bool), np.zeros(160, bool)]
    perfect = np.where(label, 5.0, -5.0)[:, None]
    noisy = perfect.copy()
    noisy[rng.choice(200, 30, replace=False)] *= -1
    for f, tight in ((perfect, True), (noisy, False)):
        lab = scoring.Labelled(
            {"qrnn": f},
            np.stack([label, label], 1),
            np.zeros(200, int),
            np.zeros(200),
            np.zeros((200, 2)),
        )
        s = scoring.flag_scores(_fset("qrnn", f), lab, np.random.default_rng(0), 500)["2"]["qrnn"]
        lo, hi = s["f1_ci"]
        assert lo <= s["f1"] <= hi
        assert (hi - lo < 1e-9) == tight
    assert 0.05 < hi - lo < 0.4


def test_debounce_confirms_after_k_consecutive_windows_and_misses_otherwise() -> None:
    p = np.array([[0.9, 0.1, 0.9, 0.9, 0.9, 0.9], [0.9, 0.9, 0.1, 0.9, 0.9, 0.1]])
    assert dynamics.confirmed_at(p, 0.5, 3).tolist() == [4, -1]
    assert dynamics.confirmed_at(p, 0.5, 1).tolist() == [0, 0]


def test_onsets_are_switches_on_within_one_direction() -> None:
    active = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [1, 1], [0, 0]], bool)
    r = SimpleNamespace(direction=np.array([1, 1, 1, -1, -1, -1]))
    rule = SimpleNamespace(active_steps=lambda _: active)
    # step 3 turns round (a new direction): not an onset though mode 2 goes off there
    assert sorted(dynamics.onsets(r, rule)) == [(1, 0), (2, 1), (4, 0)]


def test_logistic_features_find_the_harmonic_a_window_carries() -> None:
    n = 300
    t = np.arange(n) / n
    u = np.sin(2 * np.pi * t) + 0.01 * np.cos(2 * np.pi * 17 * t)
    runs = np.stack([u, np.zeros(n)], -1)[None, None]
    f = baselines.logistic_features(runs)[0]
    assert f.shape == (30,)
    assert f[0] == pytest.approx(0.0, abs=1e-5) and f[16] == pytest.approx(-2.0, abs=1e-3)
    assert np.all(np.delete(f, [0, 16]) < -4)


def test_untrained_twin_has_the_shape_and_not_the_weights_and_is_seeded() -> None:
    from afm_core.model.predictor import Predictor

    pred = Predictor.load()
    a, b, c = (baselines.untrained_twin(pred, s) for s in (0, 0, 1))
    x = np.random.default_rng(0).standard_normal((2, pred.points, 2)).astype(np.float32)
    ca, cb, cc, cp = (m(x).cells for m in (a, b, c, pred))
    assert ca.shape == cp.shape
    assert np.array_equal(ca, cb) and not np.allclose(ca, cc) and not np.allclose(ca, cp)


def test_targets_say_met_or_not_with_the_numbers() -> None:
    block = {
        "qrnn_f1": 0.9,
        "untrained_f1": 0.88,
        "harmonic_f1": 0.91,
    }
    s = {
        "mode2": block,
        "mode3": block,
        "onset_latency_periods": {"qrnn": None, "harmonic": 4.0},
        "forecast_skill_transient": 0.4,
    }
    t = model_card.targets(s)
    assert not t["mode3_qrnn_beats_untrained_by_0.05"]["met"]
    assert t["mode2_qrnn_within_0.02_of_harmonic"]["met"]
    assert t["forecast_skill_transient_above_0.3"]["met"]
    assert not t["qrnn_onset_latency_at_most_harmonic"]["met"]  # never confirmed
