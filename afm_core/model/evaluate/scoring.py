"""The scores: every source's features on a set of sweeps (the QRNN's, its untrained
twin's, the matched filter's, the logistic baseline's, the peak-to-peak control's), mode
flag F1 and AUC with a bootstrap confidence interval over sweep steps, and the mean and
spread of every number over several models (training seeds)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from afm_core.model import flags as fl
from afm_core.model.evaluate.baselines import logistic_features
from afm_core.model.evaluate.conditions import NOISE_PERCENT, noisy_runs, steady_windows
from afm_core.model.predictor import Predictor
from afm_core.sim.sweep import SweepResult

#: every source scored: the shipped ones (flags.SOURCES) and the two controls
EVAL_SOURCES = (*fl.SOURCES, "untrained", "logistic")
BOOTSTRAP = 1000


def run_cells(pred: Predictor, runs: np.ndarray, batch: int = 256) -> np.ndarray:
    """Every layer's cells (R, k, N, L m) of k consecutive windows, state carried along a run."""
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


def features(pred: Predictor, twin: Predictor | None, runs: np.ndarray) -> dict[str, np.ndarray]:
    """Features of every source for runs (R, k, N, 2): flags.run_features of the model,
    ``untrained`` (the twin's ``qrnn`` features) and ``logistic`` (harmonics 1-30 of u)."""
    out = fl.run_features(runs, run_cells(pred, runs))
    if twin is not None:
        out["untrained"] = fl.run_features(runs, run_cells(twin, runs))["qrnn"]
    out["logistic"] = logistic_features(runs)
    return out


@dataclass
class Labelled:
    """Features of every source for a set of runs, with the truth and where each run is
    from (its sweep, as a group index, and its step)."""

    features: dict[str, np.ndarray]
    active: np.ndarray  # bool (R, 2)
    group: np.ndarray  # int (R,)
    omega: np.ndarray
    ratio: np.ndarray  # (R, 2)
    names: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.active.shape[0])


def labelled(
    pred: Predictor,
    twin: Predictor | None,
    sweeps: dict[str, SweepResult],
    k: int,
    noise_percent: dict[str, float] | float,
    rule,
    rng: np.random.Generator,
) -> Labelled:
    """Every steady orbit of ``sweeps`` as k noisy periods, featurised; the noise per
    sweep (percent of :data:`ONE_GAP_RMS_NM`) or one for all."""
    from afm_core.model.evaluate.conditions import ONE_GAP_RMS_NM

    parts, active, group, omega, ratio = [], [], [], [], []
    for g, (name, r) in enumerate(sweeps.items()):
        pct = noise_percent if isinstance(noise_percent, float) else noise_percent[name]
        runs = noisy_runs(steady_windows(r), k, pct / 100 * ONE_GAP_RMS_NM, rng)
        parts.append(features(pred, twin, runs))
        active.append(rule.active_steps(r))
        group.append(np.full(r.n_steps, g))
        omega.append(r.omega)
        ratio.append(np.stack([r.ratio(2), r.ratio(3)], axis=1))
    return Labelled(
        {s: np.concatenate([p[s] for p in parts]) for s in parts[0]},
        np.concatenate(active),
        np.concatenate(group),
        np.concatenate(omega),
        np.concatenate(ratio),
        list(sweeps),
    )


def _f1_counts(flag: np.ndarray, label: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """F1 of every bootstrap resample idx (B, R) at once."""
    f, y = flag[idx], label[idx]
    tp = (f & y).sum(axis=1)
    denom = f.sum(axis=1) + y.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denom > 0, 2 * tp / np.maximum(denom, 1), np.nan)


def flag_scores(
    fset: fl.FlagSet,
    lab: Labelled,
    rng: np.random.Generator,
    n_boot: int = BOOTSTRAP,
    sources: tuple[str, ...] | None = None,
) -> dict:
    """Per mode and source: F1, its 95 % bootstrap interval (sweep steps resampled with
    replacement, the same resamples for every source), AUC and the counts; and per mode
    the bootstrap interval of the QRNN's F1 minus each control's (paired)."""
    probs = fset.probabilities(lab.features)
    flags = fset.flags(probs)
    idx = rng.integers(0, len(lab), size=(n_boot, len(lab)))
    out = {}
    for i, mode in enumerate(fl.MODES):
        label = lab.active[:, i]
        per, boots = {}, {}
        for src in sources or probs[mode]:
            if src not in probs[mode]:
                continue
            s = fl.scores(probs[mode][src], flags[mode][src], label)
            b = _f1_counts(flags[mode][src], label, idx)
            boots[src] = b
            lo, hi = np.nanpercentile(b, [2.5, 97.5]) if np.isfinite(b).any() else (np.nan,) * 2
            per[src] = {**s, "f1_ci": [float(lo), float(hi)]}
        if "qrnn" in boots:
            per["qrnn_minus"] = {}
            for other in ("untrained", "harmonic", "logistic"):
                if other in boots:
                    d = boots["qrnn"] - boots[other]
                    lo, hi = np.nanpercentile(d, [2.5, 97.5])
                    per["qrnn_minus"][other] = {
                        "diff": per["qrnn"]["f1"] - per[other]["f1"],
                        "ci": [float(lo), float(hi)],
                    }
        out[str(mode)] = per
    return out


@dataclass
class EvalConfig:
    """What ``afm eval`` measures: the noise of every score (percent), k periods a flag
    reads (1: the live node reads one window), the truth rule (any object with
    ``active_steps(r)`` and ``describe()``), seeds, the population's sizes and the
    transient periods recorded after each step."""

    noise_percent: float = NOISE_PERCENT
    k_periods: int = 1
    rule: object = None
    seed: int = 0
    population_seed: int = 0
    calibration_members: int = 16
    infamily_members: int = 4
    heldout_members: int = 8
    transient: int = 30
    onset_periods: int = 600
    forecast_periods: int = 5
    n_boot: int = BOOTSTRAP

    def __post_init__(self) -> None:
        if self.rule is None:
            from afm_core.sim.truth import default_rule

            self.rule = default_rule()


def summary_line(per_condition: dict) -> str:
    parts = []
    for n, modes in per_condition.items():
        for mode, srcs in modes.items():
            cells = [
                f"{s} {srcs[s]['f1']:.2f}"
                for s in ("qrnn", "untrained", "harmonic", "logistic")
                if s in srcs
            ]
            parts.append(f"{n} m{mode}: " + ", ".join(cells))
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
