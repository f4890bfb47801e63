"""``afm train`` and ``afm eval``: the QRNN forecaster trained on simulated sweeps, and
scored with its mode flags against the baselines, each parser beside what it runs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from afm_core.config import input_file, output_folder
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
        description="Train the QRNN on dataset1 sweeps (transient periods after every step, "
        "noise as the featurizer sees it), every 5th frequency held out; writes "
        "checkpoint.pt, model.ts, model.json and loss.png to --out.",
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
        "--noisy-targets",
        action="store_true",
        help="train on noisy next periods (default: noise on the inputs, noise-free targets)",
    )
    tr.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    tr.set_defaults(func=_cmd_train)


def _cmd_train(args: argparse.Namespace) -> int:
    import dataclasses

    from afm_core.model.train import PRESETS, train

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
    for name in ("epochs", "seed", "omega_step", "transient_periods", "target"):
        if getattr(args, name) is not None:
            over[name] = getattr(args, name)
    if args.y:
        over["y_values"] = tuple(args.y)
    if args.noisy_targets:
        over["clean_targets"] = False
    manifest = train(
        dataclasses.replace(p, **over),
        args.out,
        progress=progress_bars(args.quiet),
        log=lambda line: print(line, file=sys.stderr),
    )
    print(json.dumps(manifest["metrics"], indent=2))
    return 0


def _add_eval(sub) -> None:
    """``afm eval``."""
    ev = sub.add_parser(
        "eval",
        help="score a model's forecasts and mode flags against the baselines on held-out sweeps",
        description="Forecast skill against persistence and mode-flag F1/AUC of the QRNN probe, "
        "its best single unit, the harmonic baseline and the peak-to-peak control, on "
        "(a) held-out frequencies of dataset1, (b) dataset2, (c) another drive amplitude and "
        "any --sweep file, at several noise levels, from one and from k periods; probes are "
        "calibrated on training conditions only. Several MODELs (training seeds) give mean "
        "and spread. Writes eval.json, card.md and figures to --out.",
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
        nargs="+",
        default=[0.0, 0.5, 2.0],
        help="noise levels, percent of a one-gap sine's RMS (default: 0 0.5 2)",
    )
    ev.add_argument("--k", type=int, default=8, help="consecutive periods (default: 8)")
    ev.add_argument("--seed", type=int, default=0, help="noise seed")
    ev.add_argument("--no-cache", action="store_true", help="re-simulate the built-in sweeps")
    ev.add_argument(
        "--update-manifest",
        action="store_true",
        help="write the model card and the default alert sources into each model's manifest",
    )
    ev.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    ev.set_defaults(func=_cmd_eval)


def _cmd_eval(args: argparse.Namespace) -> int:
    # the paths first, before torch is imported and hours of simulation begin
    models = [*args.models, *(args.model or [])]
    for path in models:
        input_file(path, "a model (model.ts with its model.json)", ".ts")
    for path in args.sweep or []:
        input_file(path, "a sweep (.npz of afm sim sweep)", ".npz")
    output_folder(args.out)
    from afm_core.model import evaluate as ev
    from afm_core.model.predictor import DEFAULT_MODEL

    cfg = ev.EvalConfig(noise_percent=tuple(args.noise), k_periods=args.k, seed=args.seed)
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
    print_json({"card": result["card"], "default_sources": result["default_sources"]}, indent=1)
    return 0
