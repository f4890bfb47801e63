"""``afm eval``'s driver: every input read first, the conditions and calibrations
simulated (or taken from the cache), every model scored, then eval.json, card.md, the
first model's figures and, if asked, the models' manifests written."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from afm_core.config import UserError, output_folder
from afm_core.model.evaluate.conditions import (
    CALIBRATIONS,
    EVAL_CONDITIONS,
    ONE_GAP_RMS_NM,
    load_sweep,
    resample_sweep,
    sweeps_for,
)
from afm_core.model.evaluate.figures import plot_all
from afm_core.model.evaluate.manifest import write_cards
from afm_core.model.evaluate.model_card import (
    ablation,
    card,
    card_document,
    default_sources,
)
from afm_core.model.evaluate.scoring import EvalConfig, aggregate, calibrate_flags, evaluate
from afm_core.model.predictor import Predictor


def run_eval(
    models: list[str | Path],
    out: Path,
    sweep_files: list[Path] = (),
    cfg: EvalConfig | None = None,
    cache: Path | None = None,
    progress=lambda label, n: None,
    log: Callable[[str], None] = print,
    update_manifest: bool = False,
) -> dict:
    """Evaluate one or more models (e.g. training seeds) on the built-in conditions and
    the given sweep files; writes eval.json and the figures of the first model to out."""
    cfg = cfg or EvalConfig()
    # every input read before the first simulation and the output folder
    sweeps = {Path(f).stem: load_sweep(f) for f in sweep_files}
    preds = [Predictor.load(m) for m in models]
    points = preds[0].points
    if any(p.points != points for p in preds):
        raise UserError("models to be aggregated must read the same points per period")
    out = output_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    conds = sweeps_for(EVAL_CONDITIONS, points, cfg.transient, cache, progress)
    for name, r in sweeps.items():
        conds[name] = resample_sweep(r, points)
    cals = {name: sweeps_for(cs, points, 0, cache, progress) for name, cs in CALIBRATIONS.items()}
    per_model, fitted = [], []
    for path, pred in zip(models, preds, strict=True):
        log(f"evaluating {path}")
        fitted.append({})
        per_model.append(evaluate(pred, cfg, conds, cals, log, progress, keep=fitted[-1]))
    agg = aggregate(per_model)
    result = {
        "models": [str(m) for m in models],
        "rule": cfg.rule.describe(),
        "noise_unit": f"percent of a one-gap sine's RMS ({ONE_GAP_RMS_NM} nm), white, per "
        "sample at 250 MS/s, through the featurizer's Savitzky-Golay filters",
        "k_periods": cfg.k_periods,
        "conditions": {
            n: next((c.description for c in EVAL_CONDITIONS if c.name == n), n) for n in conds
        },
        "calibrations": {n: [c.description for c in cs] for n, cs in CALIBRATIONS.items()},
        "aggregate": agg,
        "per_model": per_model,
    }
    result["card"] = card(agg, cfg.k_periods)
    result["card_dataset1_calibration"] = card(agg, cfg.k_periods, "dataset1")
    result["default_sources"] = default_sources(agg)
    result["ablation"] = ablation(agg, cfg.k_periods)
    (out / "eval.json").write_text(json.dumps(result, indent=1, default=float) + "\n")
    (out / "card.md").write_text(card_document(result))
    # the manifest's calibration (one period, the training noise, several geometries):
    # taken from the evaluation when it ran that case, fitted here otherwise
    tag, noise_nm = "noise0.5_k1_cal-geometries", 0.5 / 100 * ONE_GAP_RMS_NM
    rng = np.random.default_rng(cfg.seed)
    sets = [
        f.get(tag)
        or calibrate_flags(
            p, list(cals["geometries"].values()), noise_nm, 1, cfg.rule, "geometries", rng
        )
        for p, f in zip(preds, fitted, strict=True)
    ]
    first, fset = preds[0], sets[0]
    figures = plot_all(first, fset, conds, out, noise_nm)
    log("wrote " + ", ".join(str(p) for p in [out / "eval.json", out / "card.md", *figures]))
    if update_manifest:
        write_cards(models, sets, result, cfg)
    return result
