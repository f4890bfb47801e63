"""What the evaluation writes into a model's manifest: ``flags``, the one probe set the
service ships (calibrated on the population, leave-one-geometry-out, each mode's default
source the one with the higher F1 on the held-out family), and ``card``, the model card
``afm eval --update-manifest`` adds."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from afm_core.model import flags as fl
from afm_core.model.evaluate.probes import shipped
from afm_core.model.predictor import Predictor


def calibrate_model(
    pred: Predictor,
    cache: Path | None = None,
    noise_percent: float = 1.0,
    calibration: str = "population",
    progress=lambda label, n: None,
    log: Callable[[str], None] = print,
    seed: int = 0,
) -> dict:
    """The manifest's ``flags`` (what ``afm train`` ships): the shipped sources' probes
    calibrated on the population (each member at its own noise, one period), each mode's
    default source the one (QRNN probe or matched filter) with the higher F1 on the
    held-out family at ``noise_percent``."""
    from afm_core.model.evaluate.model_card import default_sources
    from afm_core.model.evaluate.run import calibrate, simulate_all
    from afm_core.model.evaluate.scoring import EvalConfig, flag_scores, labelled

    cfg = EvalConfig(noise_percent=noise_percent, seed=seed, transient=0)
    rng = np.random.default_rng(seed)
    data = simulate_all(cfg, pred.points, cache, progress)
    fset, _ = calibrate(
        pred,
        None,
        data["calibration"],
        data["members"]["calibration"],
        cfg,
        rng,
        progress,
        sources=fl.SOURCES,
    )
    test = labelled(pred, None, data["conditions"]["heldout"], 1, noise_percent, cfg.rule, rng)
    held = flag_scores(fset, test, rng, 200)
    for mode, src in default_sources({"heldout": held}).items():
        fset.default_source[int(mode)] = src
        f1 = {s: held[mode][s]["f1"] for s in ("qrnn", "harmonic")}
        log(
            f"mode {mode}: held-out F1 qrnn {f1['qrnn']:.2f}, harmonic {f1['harmonic']:.2f} "
            f"-> alerts from {src}"
        )
    d = shipped(fset).to_dict()
    d["noise_percent"] = noise_percent
    d["held_out_check"] = held
    return d


def write_cards(models: list[str | Path], sets: list[fl.FlagSet], result: dict, cfg) -> None:
    """Into each model's manifest: the card of ``result`` and the model's own shipped flag
    set (flags.SOURCES only), alerting from the card's default sources."""
    from afm_core.model import export
    from afm_core.model.evaluate.model_card import card

    for path, flags in zip(models, sets, strict=True):
        module, manifest = export.load(path)
        manifest["card"] = {"evaluated_with": [str(m) for m in models], **card(result)}
        flags.default_source = {int(m): s for m, s in result["default_sources"].items()}
        manifest["flags"] = {
            **flags.to_dict(),
            "noise_percent": float(cfg.noise_percent),
            "calibration_noise": "each geometry at its own level (population ranges)",
        }
        export.save(module, path, manifest)
