"""``afm eval``: a model's forecast skill and mode flags on conditions it never saw,
beside the baselines, calibrated the same way on the same data.

Conditions (each a simulated sweep forward and backward, coarse steps of 0.002 in Omega
with a fine stretch of 1e-4 steps across the 17:1 internal resonance so that mode 3 has
enough positive steps):

- (a) ``d1_heldout``: dataset1 at y = 0.0063 at frequencies between the training ones;
- (b) ``d2``: dataset2 (the paper's other material) at y = 0.0062;
- (c) ``d1_other_y``: dataset1 at y = 0.0026, an excitation amplitude not trained on;
- any sweep file written by ``afm sim sweep`` (``--sweep FILE``).

Calibration data (the probes are fitted here, never on an evaluation condition):
``dataset1``: the training sweeps' conditions (dataset1 at y = 0.0063, 0.0041, 0.0031,
training frequencies); ``geometries``: those plus a third geometry between the two
materials (K2 = 38.74, K3 = 297) at y = 0.0063 and 0.0041, so that dataset2 stays a
geometry the calibration never saw.

Noise: white photodetector noise of 0, 0.5 and 2 % of a one-gap sine's RMS (7.07 nm),
as it reaches the featurizer's windows (:func:`afm_core.model.data.featurizer_noise`), with
the probes calibrated at the same noise. From one period (k = 1) and from k consecutive
periods: the QRNN carries its state across them and averages its features, the harmonic
baseline averages its complex DFT coefficients (its best use of k periods).

Forecast skill = 1 - NRMSE(model) / NRMSE(persistence), persistence = "the next period
is a copy of this one", NRMSE = RMSE of u over the peak-to-peak of u, against the
noise-free next period; one period ahead and rolled three periods ahead, on the
transient periods after each frequency step and on steady orbits.

The package, a module a job: :mod:`~afm_core.model.evaluate.conditions` (the sweeps,
simulated and cached), :mod:`~afm_core.model.evaluate.scoring` (flag F1/AUC and forecast
skill beside the baselines), :mod:`~afm_core.model.evaluate.model_card` (the card's tables
and markdown), :mod:`~afm_core.model.evaluate.figures` (matplotlib),
:mod:`~afm_core.model.evaluate.manifest` (what goes into a model's manifest) and
:mod:`~afm_core.model.evaluate.run` (``afm eval``'s driver). Their public names are
re-exported here.
"""

from afm_core.model.evaluate.conditions import (
    CAL_DATASET1,
    CAL_GEOMETRIES,
    CALIBRATIONS,
    EVAL_CONDITIONS,
    GEOMETRY3,
    NOISE_PERCENT,
    ONE_GAP_RMS_NM,
    Condition,
    cache_dir,
    load_sweep,
    noisy_runs,
    resample_sweep,
    simulate,
    steady_windows,
    sweeps_for,
)
from afm_core.model.evaluate.figures import plot_all
from afm_core.model.evaluate.manifest import calibrate_model, write_cards
from afm_core.model.evaluate.model_card import (
    CARD_CASES,
    CARD_SOURCES,
    ablation,
    ablation_markdown,
    better_source,
    card,
    card_document,
    card_markdown,
    default_sources,
)
from afm_core.model.evaluate.run import run_eval
from afm_core.model.evaluate.scoring import (
    EvalConfig,
    Labelled,
    aggregate,
    calibrate_flags,
    evaluate,
    flag_results,
    forecast_skill,
    labelled,
    run_cells,
    summary_line,
)

__all__ = [
    "CALIBRATIONS",
    "CAL_DATASET1",
    "CAL_GEOMETRIES",
    "CARD_CASES",
    "CARD_SOURCES",
    "EVAL_CONDITIONS",
    "GEOMETRY3",
    "NOISE_PERCENT",
    "ONE_GAP_RMS_NM",
    "Condition",
    "EvalConfig",
    "Labelled",
    "ablation",
    "ablation_markdown",
    "aggregate",
    "better_source",
    "cache_dir",
    "calibrate_flags",
    "calibrate_model",
    "card",
    "card_document",
    "card_markdown",
    "default_sources",
    "evaluate",
    "flag_results",
    "forecast_skill",
    "labelled",
    "load_sweep",
    "noisy_runs",
    "plot_all",
    "resample_sweep",
    "run_cells",
    "run_eval",
    "simulate",
    "steady_windows",
    "summary_line",
    "sweeps_for",
    "write_cards",
]
