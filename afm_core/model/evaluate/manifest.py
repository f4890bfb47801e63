"""What the evaluation writes into a model's manifest: ``flags``, the probes ``afm train``
ships (fitted on calibration sweeps, each mode's default source chosen on conditions the
calibration never saw), and ``card``, the model card ``afm eval --update-manifest`` adds
with the flag sets it fitted."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from afm_core.model import flags as fl
from afm_core.model.evaluate.conditions import (
    CALIBRATIONS,
    EVAL_CONDITIONS,
    ONE_GAP_RMS_NM,
    sweeps_for,
)
from afm_core.model.evaluate.model_card import better_source
from afm_core.model.evaluate.scoring import EvalConfig, calibrate_flags, flag_results, labelled
from afm_core.model.predictor import Predictor
from afm_core.sim.truth import ModeRule


def calibrate_model(
    pred: Predictor,
    cache: Path | None = None,
    noise_percent: float = 0.5,
    calibration: str = "geometries",
    progress=lambda label, n: None,
    log: Callable[[str], None] = print,
    seed: int = 0,
) -> dict:
    """The manifest's ``flags``: probes fitted on ``calibration`` at one period and the
    training noise, with each mode's default source the one (QRNN probe or harmonic
    baseline) with the higher F1 on (b) and (c), conditions the calibration never saw."""
    rule = ModeRule()
    rng = np.random.default_rng(seed)
    noise_nm = noise_percent / 100 * ONE_GAP_RMS_NM
    cal = sweeps_for(CALIBRATIONS[calibration], pred.points, 0, cache, progress)
    fset = calibrate_flags(pred, list(cal.values()), noise_nm, 1, rule, calibration, rng)
    unseen = sweeps_for(EVAL_CONDITIONS[1:], pred.points, 0, cache, progress)
    held = {
        n: flag_results(fset, labelled(pred, r, 1, noise_nm, rule, rng)) for n, r in unseen.items()
    }
    for mode in fl.MODES:
        f1s = {
            s: float(np.nanmean([held[c][str(mode)][s]["f1"] for c in held]))
            for s in ("qrnn", "harmonic")
        }
        fset.default_source[mode] = better_source(f1s)
        log(
            f"mode {mode}: held-out F1 qrnn {f1s['qrnn']:.2f}, harmonic {f1s['harmonic']:.2f} "
            f"-> alerts from {fset.default_source[mode]}"
        )
    d = fset.to_dict()
    d["noise_percent"] = noise_percent
    d["held_out_check"] = held
    return d


def write_cards(
    models: list[str | Path], sets: list[fl.FlagSet], result: dict, cfg: EvalConfig
) -> None:
    """Into each model's manifest: the card of ``result`` (the evaluation of all
    ``models``) and the model's own flag set, alerting from the card's default sources."""
    from afm_core.model import export

    agg = result["aggregate"]
    for path, flags in zip(models, sets, strict=True):
        module, manifest = export.load(path)
        manifest["card"] = {
            "evaluated_with": [str(m) for m in models],
            "rule": cfg.rule.describe(),
            "flags": result["card"]["rows"],
            "flags_dataset1_calibration": result["card_dataset1_calibration"]["rows"],
            "forecast": agg["forecast"],
            "default_sources": result["default_sources"],
            "ablation": result["ablation"],
        }
        flags.default_source = {int(m): s for m, s in result["default_sources"].items()}
        manifest["flags"] = {**flags.to_dict(), "noise_percent": 0.5}
        export.save(module, path, manifest)
