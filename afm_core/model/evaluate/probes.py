"""Probes that cannot flatter themselves: the L2 penalty and the threshold of each
source's probe chosen by leave-one-geometry-out cross-validation on the calibration
population, so that a probe with more features than it has windows (the ``qrnn``
source: 384) gets no perfect separation for free. The calibration F1 reported is the
out-of-fold one (below 1 is normal)."""

from __future__ import annotations

import numpy as np

from afm_core.model import flags as fl

#: L2 penalties tried (on standardised coefficients, per sample lambda / n)
L2_GRID = (1.0, 10.0, 100.0, 1000.0, 10000.0)


def out_of_fold(
    source: str,
    features: dict[str, np.ndarray],
    label: np.ndarray,
    groups: np.ndarray,
    l2: float,
) -> np.ndarray:
    """P(active) of every window from a probe fitted on every other group."""
    prob = np.full(label.shape, np.nan)
    for g in np.unique(groups):
        test = groups == g
        train = ~test
        if label[train].all() or not label[train].any():
            prob[test] = float(label[train].mean())
            continue
        probe = fl.fit_probe(source, {k: v[train] for k, v in features.items()}, label[train], l2)
        prob[test] = probe.probability({k: v[test] for k, v in features.items()})
    return prob


def cv_probe(
    source: str,
    features: dict[str, np.ndarray],
    label: np.ndarray,
    groups: np.ndarray,
    l2_grid: tuple[float, ...] = L2_GRID,
) -> fl.Probe:
    """The probe of ``source``: the penalty with the best out-of-fold F1 (leave one group,
    a geometry, out; the stronger penalty on a tie), refitted on every group, with the
    threshold that maximised the out-of-fold F1."""
    label = np.asarray(label, bool)
    best = None
    tried = {}
    for l2 in l2_grid:
        prob = out_of_fold(source, features, label, groups, l2)
        t = fl.best_threshold(prob, label)
        score = fl.f1(prob >= t, label)
        tried[f"{l2:g}"] = score
        if best is None or score >= best[0] - 1e-12:
            best = (score, l2, t, prob)
    score, l2, t, prob = best
    probe = fl.fit_probe(source, features, label, l2)
    probe.threshold = t
    probe.calibration = {
        **fl.scores(prob, prob >= t, label),
        "method": "leave-one-geometry-out",
        "folds": int(np.unique(groups).size),
        "l2": l2,
        "f1_by_l2": tried,
    }
    return probe


def calibrate_cv(
    features: dict[str, np.ndarray],
    active: np.ndarray,
    groups: np.ndarray,
    rule: str,
    sources: tuple[str, ...],
    k_periods: int,
    calibration_data: str,
    progress=None,
) -> fl.FlagSet:
    """Probes for modes 2 and 3 from every source, cross-validated across geometries."""
    probes: dict[int, dict[str, fl.Probe]] = {}
    for i, m in enumerate(fl.MODES):
        probes[m] = {}
        for s in sources:
            probes[m][s] = cv_probe(s, features, active[:, i], groups)
            if progress:
                progress(1)
    return fl.FlagSet(probes, {m: "harmonic" for m in fl.MODES}, rule, k_periods, calibration_data)


def shipped(fset: fl.FlagSet) -> fl.FlagSet:
    """The part of ``fset`` the live service can compute (flags.SOURCES)."""
    return fl.FlagSet(
        {m: {s: p for s, p in by.items() if s in fl.SOURCES} for m, by in fset.probes.items()},
        dict(fset.default_source),
        fset.rule,
        fset.k_periods,
        fset.calibration_data,
    )
