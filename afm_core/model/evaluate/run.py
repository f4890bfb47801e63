"""``afm eval``'s driver: every input read first; the population (calibration members,
in-family test members, the held-out family) and the paper's conditions simulated (or
taken from the cache); the disjointness check; per model one probe set calibrated on the
population (leave-one-geometry-out) and scored, never refitted, on every condition, with
the untrained twin, the matched filter and the logistic baseline beside it; the dynamics
on the held-out family; then eval.json (with its ``summary``), card.md, the first
model's figures and, if asked, the models' manifests."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from afm_core.config import UserError, output_folder
from afm_core.model import population as pop
from afm_core.model.evaluate import disjoint
from afm_core.model.evaluate.baselines import untrained_twin
from afm_core.model.evaluate.conditions import (
    EVAL_CONDITIONS,
    ONE_GAP_RMS_NM,
    load_sweep,
    resample_sweep,
    sweeps_for,
    sweeps_of,
)
from afm_core.model.evaluate.dynamics import forecast_skill, onset_latency
from afm_core.model.evaluate.figures import plot_all
from afm_core.model.evaluate.manifest import write_cards
from afm_core.model.evaluate.model_card import card_document, default_sources, summary
from afm_core.model.evaluate.probes import calibrate_cv, shipped
from afm_core.model.evaluate.scoring import (
    EVAL_SOURCES,
    EvalConfig,
    aggregate,
    flag_scores,
    labelled,
    summary_line,
)
from afm_core.model.predictor import Predictor


def populations(cfg: EvalConfig) -> dict[str, list[pop.Member]]:
    """The calibration members, fresh members of the same ranges, the held-out family."""
    s = cfg.population_seed
    return {
        "calibration": pop.sample(pop.CALIBRATION, cfg.calibration_members, s),
        "infamily": pop.sample(pop.CALIBRATION, cfg.infamily_members, s + 1000, "infamily"),
        "heldout": pop.sample(pop.HELDOUT, cfg.heldout_members, s),
    }


def simulate_all(cfg: EvalConfig, points: int, cache, progress) -> dict:
    """Every sweep the evaluation reads: {"calibration": {member: sweep}, "conditions":
    {condition: {sweep name: sweep}}} (transients only where the dynamics read them)."""
    members = populations(cfg)
    cal = sweeps_of(members["calibration"], points, 0, cache, progress)
    conds = {
        "heldout": sweeps_of(members["heldout"], points, cfg.transient, cache, progress),
        "infamily": sweeps_of(members["infamily"], points, cfg.transient, cache, progress),
    }
    for c, r in sweeps_for(EVAL_CONDITIONS, points, 0, cache, progress).items():
        conds[c] = {c: r}
    return {"members": members, "calibration": cal, "conditions": conds}


def calibrate(
    pred: Predictor,
    twin: Predictor | None,
    cal: dict,
    members: list[pop.Member],
    cfg: EvalConfig,
    rng: np.random.Generator,
    progress=lambda label, n: None,
    sources: tuple[str, ...] = EVAL_SOURCES,
):
    """One probe set on the calibration population, each member at its own noise."""
    noise = {m.name: m.noise_percent for m in members}
    lab = labelled(pred, twin, cal, cfg.k_periods, noise, cfg.rule, rng)
    bar = progress("calibrate", 2 * len(sources))
    fset = calibrate_cv(
        lab.features,
        lab.active,
        lab.group,
        cfg.rule.describe(),
        sources,
        cfg.k_periods,
        f"population: {pop.CALIBRATION.describe()} ({len(members)} geometries)",
        bar,
    )
    return fset, lab


def evaluate(
    pred: Predictor,
    cfg: EvalConfig,
    data: dict,
    log: Callable[[str], None] = print,
    progress=lambda label, n: None,
) -> tuple[dict, object]:
    """One model's scores (and its full probe set, controls included)."""
    rng = np.random.default_rng(cfg.seed)
    twin = untrained_twin(pred, cfg.seed)
    t = time.perf_counter()
    fset, lab = calibrate(
        pred, twin, data["calibration"], data["members"]["calibration"], cfg, rng, progress
    )
    log(
        f"calibrated {len(lab)} windows of {len(data['calibration'])} geometries in "
        f"{time.perf_counter() - t:.0f} s; out-of-fold F1 "
        + ", ".join(
            f"m{m} {s} {fset.probes[m][s].calibration['f1']:.2f}"
            for m in (2, 3)
            for s in ("qrnn", "untrained", "harmonic", "logistic")
        )
    )
    flags = {}
    for name, sweeps in data.get("scored", data["conditions"]).items():
        test = labelled(pred, twin, sweeps, cfg.k_periods, float(cfg.noise_percent), cfg.rule, rng)
        flags[name] = flag_scores(fset, test, rng, cfg.n_boot)
    log("flags: " + summary_line(flags))
    held = data["conditions"]["heldout"]
    t = time.perf_counter()
    dyn = {
        "onset_latency": onset_latency(
            pred, twin, fset, held, cfg.rule, cfg.noise_percent, rng, cfg.onset_periods
        )
        if cfg.k_periods == 1
        else {"events": 0, "note": "measured for k = 1 only (the live node reads one window)"},
        "forecast": forecast_skill(pred, held, cfg.noise_percent, rng, cfg.forecast_periods),
        "forecast_untrained": forecast_skill(
            twin, held, cfg.noise_percent, rng, cfg.forecast_periods
        ),
    }
    log(f"dynamics in {time.perf_counter() - t:.0f} s")
    calib = {
        m: {
            s: {k: p.calibration.get(k) for k in ("f1", "auc", "l2", "positives", "n")}
            for s, p in by.items()
        }
        for m, by in fset.probes.items()
    }
    result = {"flags": flags, "dynamics": dyn, "calibration_out_of_fold": calib}
    return result, fset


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
    """Evaluate one or more models (e.g. training seeds); writes eval.json, card.md and
    the figures of the first model to ``out``; the summary is the first model's."""
    cfg = cfg or EvalConfig()
    start = time.perf_counter()
    sweeps = {Path(f).stem: load_sweep(f) for f in sweep_files}
    preds = [Predictor.load(m) for m in models]
    points = preds[0].points
    if any(p.points != points for p in preds):
        raise UserError("models to be aggregated must read the same points per period")
    out = output_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    data = simulate_all(cfg, points, cache, progress)
    for name, r in sweeps.items():
        data["conditions"][name] = {name: resample_sweep(r, points)}
    evaluated = {f"{c}/{n}": r for c, rs in data["conditions"].items() for n, r in rs.items()}
    check = disjoint.check(data["calibration"], evaluated)
    # a step whose orbit is a calibration orbit (free-air sines of another cantilever at
    # the same amplitude) is not held out: it is left out of the flag scores, counted
    for c, rs in data["conditions"].items():
        for n in rs:
            near = check["per_condition"][f"{c}/{n}"]  # shared steps are near ones too
            data.setdefault("scored", {}).setdefault(c, {})[n] = disjoint.drop_steps(
                rs[n], near["near_steps"]
            )
    excluded = sum(len(v["near_steps"]) for v in check["per_condition"].values())
    shared = sum(v["shared_steps"] for v in check["per_condition"].values())
    check["excluded_from_flag_scores"] = excluded
    check["scored_disjoint"] = shared == 0
    log(
        f"calibration and evaluation: {shared} shared steps, {excluded} orbits within "
        f"{check['tolerance']:g} of a calibration orbit (left out of the flag scores)"
    )
    per_model, sets = [], []
    for path, pred in zip(models, preds, strict=True):
        log(f"evaluating {path}")
        res, fset = evaluate(pred, cfg, data, log, progress)
        per_model.append(res)
        sets.append(fset)
    first = per_model[0]
    members = data["members"]
    result = {
        "models": [str(m) for m in models],
        "rule": cfg.rule.describe(),
        "noise_percent": float(cfg.noise_percent),
        "noise_unit": f"percent of a one-gap sine's RMS ({ONE_GAP_RMS_NM} nm), white, per "
        "sample at 250 MS/s, through the featurizer's Savitzky-Golay filters",
        "k_periods": cfg.k_periods,
        "population": {k: [m.describe() for m in v] for k, v in members.items()},
        "conditions": {
            "heldout": f"held-out family ({len(members['heldout'])} geometries): "
            + pop.HELDOUT.describe(),
            "infamily": f"fresh geometries of the calibration ranges ({len(members['infamily'])})",
            **{c.name: c.description for c in EVAL_CONDITIONS},
            **{n: f"sweep file {n}" for n in sweeps},
        },
        "calibration": {
            "population": pop.CALIBRATION.describe(),
            "geometries": len(members["calibration"]),
            "windows": int(sum(r.n_steps for r in data["calibration"].values())),
            "noise": "each geometry at its own noise level (drawn with it)",
            "method": "L2 and threshold by leave-one-geometry-out cross-validation",
            "out_of_fold": first["calibration_out_of_fold"],
        },
        "disjoint": check,
        "flags": first["flags"],
        "dynamics": first["dynamics"],
    }
    if len(per_model) > 1:
        result["aggregate"] = aggregate(per_model)
        result["per_model"] = per_model
    held = pop.HELDOUT
    result["summary"] = summary(
        result,
        f"K2 {held.K2[0]:g}-{held.K2[1]:g} and K3 {held.K3[0]:g}-{held.K3[1]:g} (calibration: "
        f"K2 {pop.CALIBRATION.K2[0]:g}-{pop.CALIBRATION.K2[1]:g}, K3 {pop.CALIBRATION.K3[0]:g}-"
        f"{pop.CALIBRATION.K3[1]:g}): both internal resonances at frequencies no calibration "
        f"geometry has; {len(members['heldout'])} geometries, Q, E*, y drawn as in calibration",
    )
    result["default_sources"] = default_sources(result["flags"])
    result["wall_s"] = time.perf_counter() - start
    (out / "eval.json").write_text(json.dumps(result, indent=1, default=float) + "\n")
    (out / "card.md").write_text(card_document(result))
    ship = [shipped(f) for f in sets]
    for f in ship:
        f.default_source = {int(m): s for m, s in result["default_sources"].items()}
    conds = {n: r for rs in data["conditions"].values() for n, r in list(rs.items())[:1]}
    figures = plot_all(
        preds[0], ship[0], conds, out, cfg.noise_percent / 100 * ONE_GAP_RMS_NM, cfg.rule
    )
    log("wrote " + ", ".join(str(p) for p in [out / "eval.json", out / "card.md", *figures]))
    if update_manifest:
        write_cards(models, ship, result, cfg)
    return result
