"""The scores: mode-flag F1/AUC of the QRNN probe and the baselines (harmonic, peak-to-peak,
all-positive), their probes fitted on calibration sweeps at the same noise and k, and
forecast skill against persistence, for one model on every condition; then the mean and
spread of every number over several models (training seeds)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from afm_core.model import flags as fl
from afm_core.model.data import channels, featurizer_noise
from afm_core.model.evaluate.conditions import (
    NOISE_PERCENT,
    ONE_GAP_RMS_NM,
    noisy_runs,
    steady_windows,
)
from afm_core.model.predictor import Predictor
from afm_core.sim.sweep import SweepResult
from afm_core.sim.truth import ModeRule


def run_cells(pred: Predictor, runs: np.ndarray, batch: int = 256) -> np.ndarray:
    """Last-layer cells (S, k, N, m) of k consecutive windows, state carried along a run."""
    out = []
    for i in range(0, runs.shape[0], batch):
        part = runs[i : i + batch]
        state = None
        cells = []
        for j in range(part.shape[1]):
            step = pred(part[:, j], state)
            state = step.state
            cells.append(step.cells)
        out.append(np.stack(cells, axis=1))
    return np.concatenate(out)


@dataclass
class Labelled:
    """Features of every source for a set of runs, with the truth."""

    features: dict[str, np.ndarray]
    active: np.ndarray  # bool (R, 2)
    omega: np.ndarray
    direction: np.ndarray
    ratio: np.ndarray  # (R, 2)

    @staticmethod
    def concat(parts: list[Labelled]) -> Labelled:
        return Labelled(
            {s: np.concatenate([p.features[s] for p in parts]) for s in parts[0].features},
            np.concatenate([p.active for p in parts]),
            np.concatenate([p.omega for p in parts]),
            np.concatenate([p.direction for p in parts]),
            np.concatenate([p.ratio for p in parts]),
        )


def labelled(
    pred: Predictor,
    r: SweepResult,
    k: int,
    noise_nm: float,
    rule: ModeRule,
    rng: np.random.Generator,
) -> Labelled:
    runs = noisy_runs(steady_windows(r), k, noise_nm, rng)
    feats = fl.run_features(runs, run_cells(pred, runs))
    ratio = np.stack([r.ratio(2), r.ratio(3)], axis=1)
    return Labelled(feats, rule.active_steps(r), r.omega, r.direction, ratio)


def forecast_skill(
    pred: Predictor, r: SweepResult, noise_nm: float, rng: np.random.Generator, ahead: int
) -> dict[str, float]:
    """NRMSE of the model's rolled forecast ``ahead`` periods after every transient period
    (and every steady orbit) and of persistence, against the noise-free future."""
    p = r.params
    steady = steady_windows(r)  # (S, N, 2)
    K = r.transient_q.shape[1]
    trans = channels(r.transient_q, r.transient_qdot, p.gap_nm, p.omega0_rad_s)  # (S, K, N, 2)
    seq = np.concatenate([trans, np.repeat(steady[:, None], ahead + 1, axis=1)], axis=1)
    out = {}
    # every other transient period: the same statistics at half the cost
    for name, starts in (("transient", range(0, K, 2)), ("steady", [K])):
        x = np.concatenate([seq[:, s] for s in starts])
        future = np.concatenate(
            [seq[:, s + 1 : s + 1 + ahead].reshape(seq.shape[0], -1, 2) for s in starts]
        )
        xn = x + featurizer_noise(x.shape[:-1], noise_nm, rng) if noise_nm else x
        model = np.concatenate(
            [pred.next_period(xn[i : i + 512], ahead) for i in range(0, len(xn), 512)]
        )
        persist = np.tile(xn, (1, ahead, 1))
        ptp = np.ptp(x[..., 0], axis=1).mean()
        m_err = float(np.sqrt(np.mean((model[..., 0] - future[..., 0]) ** 2)) / ptp)
        p_err = float(np.sqrt(np.mean((persist[..., 0] - future[..., 0]) ** 2)) / ptp)
        out[f"{name}_nrmse"] = m_err
        out[f"{name}_persistence_nrmse"] = p_err
        out[f"{name}_skill"] = 1 - m_err / p_err if p_err > 0 else float("nan")
    return out


@dataclass
class EvalConfig:
    noise_percent: tuple[float, ...] = NOISE_PERCENT
    k_periods: int = 8
    rule: ModeRule = field(default_factory=ModeRule)
    seed: int = 0
    transient: int = 8


def flag_results(cal: fl.FlagSet, test: Labelled) -> dict:
    probs = cal.probabilities(test.features)
    flags = cal.flags(probs)
    return {
        str(mode): {
            src: fl.scores(probs[mode][src], flags[mode][src], test.active[:, i])
            for src in probs[mode]
        }
        for i, mode in enumerate(fl.MODES)
    }


def calibrate_flags(
    pred: Predictor,
    sweeps: list[SweepResult],
    noise_nm: float,
    k: int,
    rule: ModeRule,
    name: str,
    rng: np.random.Generator,
) -> fl.FlagSet:
    """Probes for every source fitted on ``sweeps`` at the given noise and k."""
    cal = Labelled.concat([labelled(pred, r, k, noise_nm, rule, rng) for r in sweeps])
    return fl.calibrate(
        cal.features, cal.active, rule.describe(), k_periods=k, calibration_data=name
    )


def evaluate(
    pred: Predictor,
    cfg: EvalConfig,
    conditions: dict[str, SweepResult],
    calibration_sweeps: dict[str, dict[str, SweepResult]],
    log: Callable[[str], None] = print,
    progress: Callable[[str, int], Callable[[int], None] | None] = lambda label, n: None,
    keep: dict[str, fl.FlagSet] | None = None,
) -> dict:
    """Flags (every calibration x noise x k) and forecast skill on every condition.

    calibration_sweeps: calibration name -> {sweep name: sweep}; a sweep shared by two
    calibrations is featurised once per noise and k. keep: filled with the fitted flag
    sets by tag (``noise0.5_k1_cal-geometries``), for the figures and the manifest.
    """
    rng = np.random.default_rng(cfg.seed)
    rule = cfg.rule
    result: dict = {"rule": rule.describe(), "flags": {}, "forecast": {}, "calibrations": {}}
    ks = sorted({1, cfg.k_periods})
    cal_names = sorted({n for sweeps in calibration_sweeps.values() for n in sweeps})
    all_cal = {n: r for sweeps in calibration_sweeps.values() for n, r in sweeps.items()}
    bar = progress("eval", len(cfg.noise_percent) * (len(ks) + 1))
    for pct in cfg.noise_percent:
        noise_nm = pct / 100 * ONE_GAP_RMS_NM
        for k in ks:
            tests = {n: labelled(pred, r, k, noise_nm, rule, rng) for n, r in conditions.items()}
            cal_feats = {n: labelled(pred, all_cal[n], k, noise_nm, rule, rng) for n in cal_names}
            for cal_name, sweeps in calibration_sweeps.items():
                cal = Labelled.concat([cal_feats[n] for n in sweeps])
                fset = fl.calibrate(
                    cal.features,
                    cal.active,
                    rule.describe(),
                    k_periods=k,
                    calibration_data=cal_name,
                )
                tag = f"noise{pct:g}_k{k}_cal-{cal_name}"
                if keep is not None:
                    keep[tag] = fset
                result["flags"][tag] = {n: flag_results(fset, t) for n, t in tests.items()}
                result["calibrations"][tag] = {
                    "sweeps": list(sweeps),
                    "positives": [int(x) for x in cal.active.sum(axis=0)],
                    "n": len(cal.active),
                }
                log(f"flags {tag}: " + summary_line(result["flags"][tag]))
            if bar:
                bar(1)
        for n, r in conditions.items():
            if r.transient_q.shape[1] == 0:
                continue
            result["forecast"][f"noise{pct:g}_{n}"] = {
                f"{a}_ahead": forecast_skill(pred, r, noise_nm, rng, a) for a in (1, 3)
            }
        if bar:
            bar(1)
    return result


def summary_line(per_condition: dict) -> str:
    parts = []
    for n, modes in per_condition.items():
        for mode, srcs in modes.items():
            q, h = srcs["qrnn"], srcs["harmonic"]
            parts.append(
                f"{n} m{mode} qrnn {q['f1']:.2f}/{q['auc']:.2f} harm {h['f1']:.2f}/{h['auc']:.2f}"
            )
    return "; ".join(parts)


def aggregate(results: list[dict]) -> dict:
    """Mean and spread (sample std) over models of every number in their results."""

    def walk(items: list):
        first = items[0]
        if isinstance(first, dict):
            return {k: walk([it[k] for it in items]) for k in first if all(k in it for it in items)}
        if isinstance(first, (int, float)) and not isinstance(first, bool):
            a = np.asarray(items, float)
            ok = a[~np.isnan(a)]
            return {
                "mean": float(ok.mean()) if ok.size else float("nan"),
                "std": float(ok.std(ddof=1)) if ok.size > 1 else 0.0,
                "min": float(ok.min()) if ok.size else float("nan"),
                "max": float(ok.max()) if ok.size else float("nan"),
            }
        return first

    return walk(results)
