"""``afm train`` and ``afm eval``: the QRNN forecaster trained on simulated sweeps, and
scored with its mode flags against the baselines, each parser beside what it runs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from afm_core.config import UserError, input_file, output_folder
from services._sim_args import progress_bars
from services.commands import print_json


def add(sub) -> None:
    """``afm train`` and ``afm eval``, on the top-level subparsers ``sub``."""
    _add_train(sub)
    _add_eval(sub)


def _add_train(sub) -> None:
    """``afm train``."""
    tr = sub.add_parser(
        "train",
        help="train the QRNN forecaster on simulated sweeps, export TorchScript + manifest",
        description="Train the QRNN on dataset1 sweeps, or with --population on N seeded "
        "geometries of the calibration ranges (never the held-out family), with transient "
        "periods after every step and noise as the featurizer sees it, every 5th frequency "
        "held out; writes checkpoint.pt, model.ts, model.json and loss.png to --out.",
    )
    tr.add_argument(
        "--preset",
        choices=["default", "paper"],
        default="default",
        help="default: 3 x 64 units, 300 points (CPU); paper: 3 x 352, 1500 (GPU)",
    )
    tr.add_argument("--out", required=True, metavar="DIR", help="output directory")
    tr.add_argument("--epochs", type=int, help="epochs (default: the preset's)")
    tr.add_argument("--seed", type=int, help="seed (default: 0)")
    tr.add_argument("--hidden", type=int, help="units per layer (default: the preset's)")
    tr.add_argument("--points", type=int, help="points per period (default: the preset's)")
    tr.add_argument("--y", type=float, action="append", help="drive amplitude, repeatable")
    tr.add_argument("--omega-step", type=float, help="frequency step of the sweeps")
    tr.add_argument("--transient-periods", type=int, help="periods recorded after each step")
    tr.add_argument(
        "--target",
        choices=["raw", "residual", "delta"],
        help="raw u and u-dot, the residual after the fitted fundamental, or the change from "
        "this period to the next",
    )
    tr.add_argument(
        "--population",
        type=int,
        metavar="N",
        help="train on N geometries drawn from the calibration ranges, each over its own grid "
        "at its own noise level, with --transient-periods (default here: 50) after every "
        "step; sweeps cached",
    )
    tr.add_argument(
        "--population-seed", type=int, help="seed of the drawn geometries (default: 2000)"
    )
    tr.add_argument(
        "--noise-nm",
        type=float,
        help="input noise, nm RMS a sample (default: the preset's 0.035; with --population: "
        "each geometry's own)",
    )
    tr.add_argument(
        "--udot-weight",
        type=float,
        help="weight of the u-dot channel in the loss, u's being 1 (default: 1)",
    )
    tr.add_argument(
        "--no-calibrate",
        action="store_true",
        help="skip the mode-flag probes after training (afm eval calibrates its own)",
    )
    tr.add_argument("--no-cache", action="store_true", help="re-simulate population sweeps")
    tr.add_argument(
        "--noisy-targets",
        action="store_true",
        help="train on noisy next periods (default: noise on the inputs, noise-free targets)",
    )
    tr.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    tr.set_defaults(func=_cmd_train)


def _cmd_train(args: argparse.Namespace) -> int:
    import dataclasses

    from afm_core.model.train import POPULATION_TRANSIENT_PERIODS, PRESETS, train

    if args.population is not None and args.population < 1:
        raise UserError("--population needs at least 1 geometry")

    p = PRESETS[args.preset]
    model = p.model
    if args.hidden or args.points:
        model = dataclasses.replace(
            model,
            hidden=args.hidden or model.hidden,
            points=args.points or model.points,
            horizon=None,
        )
    over = {"model": model}
    if args.population:
        over["transient_periods"] = POPULATION_TRANSIENT_PERIODS
    for name in (
        "epochs",
        "seed",
        "omega_step",
        "transient_periods",
        "target",
        "population",
        "population_seed",
        "udot_weight",
    ):
        if getattr(args, name) is not None:
            over[name] = getattr(args, name)
    if args.y:
        over["y_values"] = tuple(args.y)
    if args.noise_nm is not None:
        over.update(noise_rms_nm=args.noise_nm, member_noise=False)
    if args.noisy_targets:
        over["clean_targets"] = False
    if args.no_calibrate:
        over["calibrate"] = False
    cache = None
    if args.population and not args.no_cache:
        from afm_core.model.evaluate import cache_dir

        cache = cache_dir()
    manifest = train(
        dataclasses.replace(p, **over),
        args.out,
        progress=progress_bars(args.quiet),
        log=lambda line: print(line, file=sys.stderr),
        cache=cache,
    )
    print(json.dumps(manifest["metrics"], indent=2))
    return 0


def _add_eval(sub) -> None:
    """``afm eval``."""
    ev = sub.add_parser(
        "eval",
        help="score a model's mode flags and forecasts against its controls on held-out "
        "cantilevers",
        description="Calibrates one probe set per model on a seeded population of geometries "
        "(leave-one-geometry-out; the set --update-manifest ships) and scores it, never "
        "refitted, on a held-out family of geometries (K2, K3 outside the calibration "
        "ranges), fresh geometries of the calibration ranges, dataset2, dataset1 at "
        "y = 0.0026 and any --sweep file: F1 with bootstrap CIs of the QRNN probe beside its "
        "untrained twin, the matched filter (harmonics 6 and 17), a logistic regression on "
        "harmonics 1-30 and the peak-to-peak control; onset latency and forecast skill "
        "after steps. Several MODELs (training seeds) give mean and spread. Writes "
        "eval.json (with its summary), card.md and figures to --out.",
    )
    ev.add_argument("models", nargs="*", metavar="MODEL", help="model.ts (default: shipped)")
    ev.add_argument(
        "--model",
        action="append",
        metavar="MODEL",
        help="a model.ts, as MODEL, spelt as the other commands spell it; repeatable",
    )
    ev.add_argument(
        "-o", "--out", type=Path, default=Path("eval"), help="output folder (default: eval)"
    )
    ev.add_argument("--sweep", type=Path, action="append", help="a sweep .npz, repeatable")
    ev.add_argument(
        "--noise",
        type=float,
        default=1.0,
        help="noise of every score, percent of a one-gap sine's RMS (default: 1)",
    )
    ev.add_argument(
        "--k", type=int, default=1, help="consecutive periods a flag reads (default: 1, as live)"
    )
    ev.add_argument("--seed", type=int, default=0, help="noise and untrained-twin seed")
    ev.add_argument(
        "--population",
        type=int,
        nargs=3,
        metavar=("CAL", "INFAMILY", "HELDOUT"),
        help="geometries drawn for calibration, in-family test, held-out family (default: 16 4 8)",
    )
    ev.add_argument(
        "--transient", type=int, default=30, help="periods recorded after each step (default: 30)"
    )
    ev.add_argument(
        "--onset-periods",
        type=int,
        default=600,
        help="periods integrated after each step that switches a mode on, for the onset "
        "latency (default: 600; a mode pumped up by its internal resonance takes hundreds)",
    )
    ev.add_argument(
        "--truth",
        choices=("resonance", "ratio"),
        default="resonance",
        help="what 'mode active' means: resonance (the mode amplified by its internal "
        "resonance, docs/truth.md; the default) or ratio (RMS(q_i)/RMS(q1) above a fixed "
        "cut, the old rule, for comparison)",
    )
    ev.add_argument("--no-cache", action="store_true", help="re-simulate the built-in sweeps")
    ev.add_argument(
        "--update-manifest",
        action="store_true",
        help="write the model card, the calibrated probe set and the default alert sources "
        "into each model's manifest",
    )
    ev.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    ev.set_defaults(func=_cmd_eval)


def _cmd_eval(args: argparse.Namespace) -> int:
    # the paths first, before torch is imported and minutes of simulation begin
    models = [*args.models, *(args.model or [])]
    for path in models:
        input_file(path, "a model (model.ts with its model.json)", ".ts")
    for path in args.sweep or []:
        input_file(path, "a sweep (.npz of afm sim sweep)", ".npz")
    output_folder(args.out)
    from afm_core.model import evaluate as ev
    from afm_core.model.predictor import DEFAULT_MODEL

    sizes = {}
    if args.population:
        if min(args.population) < 2:
            raise UserError("--population needs at least 2 geometries of each kind")
        sizes = dict(
            zip(
                ("calibration_members", "infamily_members", "heldout_members"),
                args.population,
                strict=True,
            )
        )
    cfg = ev.EvalConfig(
        noise_percent=args.noise,
        k_periods=args.k,
        seed=args.seed,
        transient=args.transient,
        onset_periods=args.onset_periods,
        rule=ev.truth_rule(args.truth),
        **sizes,
    )
    result = ev.run_eval(
        models or [DEFAULT_MODEL],
        args.out,
        sweep_files=args.sweep or [],
        cfg=cfg,
        cache=None if args.no_cache else ev.cache_dir(),
        progress=progress_bars(args.quiet),
        log=lambda line: print(line, file=sys.stderr),
        update_manifest=args.update_manifest,
    )
    print_json(
        {"summary": result["summary"], "default_sources": result["default_sources"]}, indent=1
    )
    return 0
