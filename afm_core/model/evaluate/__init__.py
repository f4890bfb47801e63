"""``afm eval``: an evaluation that cannot flatter. A model's mode flags and forecast on
cantilevers and samples it never saw, with the probes the service ships, beside the
controls that say whether the network earns its place.

- Calibration: one probe set per model, fitted on a seeded population of geometries
  (:mod:`afm_core.model.population`: K2, K3, the Q's, E*, y and the noise level drawn
  from ranges), L2 penalty and threshold chosen by leave-one-geometry-out
  cross-validation (:mod:`~afm_core.model.evaluate.probes`). That set is what
  ``--update-manifest`` writes and what every score uses: never refitted per condition.
- Conditions: the held-out family (K2 and K3 outside the calibration ranges), fresh
  members of the calibration ranges, the paper's dataset2 and dataset1 at y = 0.0026, any
  ``--sweep`` file; checked disjoint from the calibration (no shared step, no orbit
  within 1e-4 of a calibration orbit: :mod:`~afm_core.model.evaluate.disjoint`).
- Sources beside each QRNN one: its untrained twin (same shape, manifest and probe,
  random weights, seeded), the matched filter (the DFT at harmonics 6 and 17, the
  ``harmonic`` source), a regularised logistic regression on harmonics 1-30 of u over
  the same periods, and the peak-to-peak control; every F1 with a 95 % bootstrap
  interval over sweep steps (:mod:`~afm_core.model.evaluate.scoring`).
- Dynamics on the held-out family with transients
  (:mod:`~afm_core.model.evaluate.dynamics`): onset latency after a step that switches
  a mode on (the same debounce for every source), forecast skill against persistence
  over the first periods after each step and after jumps.

eval.json's ``summary`` holds the headline numbers and whether each target is met
(:mod:`~afm_core.model.evaluate.model_card`); :mod:`~afm_core.model.evaluate.run` is the
driver.
"""

from afm_core.model.evaluate.baselines import logistic_features, untrained_twin
from afm_core.model.evaluate.conditions import (
    EVAL_CONDITIONS,
    NOISE_PERCENT,
    ONE_GAP_RMS_NM,
    Condition,
    cache_dir,
    load_sweep,
    noisy_runs,
    resample_sweep,
    simulate,
    simulate_member,
    steady_windows,
    sweeps_for,
    sweeps_of,
)
from afm_core.model.evaluate.disjoint import check as check_disjoint
from afm_core.model.evaluate.dynamics import forecast_skill, onset_latency, onsets
from afm_core.model.evaluate.figures import plot_all
from afm_core.model.evaluate.manifest import calibrate_model, write_cards
from afm_core.model.evaluate.model_card import (
    better_source,
    card,
    card_document,
    card_markdown,
    default_sources,
    summary,
    targets,
)
from afm_core.model.evaluate.probes import calibrate_cv, cv_probe, shipped
from afm_core.model.evaluate.run import calibrate, evaluate, populations, run_eval, simulate_all
from afm_core.model.evaluate.scoring import (
    EVAL_SOURCES,
    EvalConfig,
    Labelled,
    aggregate,
    features,
    flag_scores,
    labelled,
    run_cells,
    summary_line,
)
from afm_core.sim.truth import rule as truth_rule

__all__ = [
    "EVAL_CONDITIONS",
    "EVAL_SOURCES",
    "NOISE_PERCENT",
    "ONE_GAP_RMS_NM",
    "Condition",
    "EvalConfig",
    "Labelled",
    "aggregate",
    "better_source",
    "cache_dir",
    "calibrate",
    "calibrate_cv",
    "calibrate_model",
    "card",
    "card_document",
    "card_markdown",
    "check_disjoint",
    "cv_probe",
    "default_sources",
    "evaluate",
    "features",
    "flag_scores",
    "forecast_skill",
    "labelled",
    "load_sweep",
    "logistic_features",
    "noisy_runs",
    "onset_latency",
    "onsets",
    "plot_all",
    "populations",
    "resample_sweep",
    "run_cells",
    "run_eval",
    "shipped",
    "simulate",
    "simulate_all",
    "simulate_member",
    "steady_windows",
    "summary",
    "summary_line",
    "sweeps_for",
    "sweeps_of",
    "targets",
    "truth_rule",
    "untrained_twin",
    "write_cards",
]
