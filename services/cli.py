"""``afm``: the one command of ModeWatch. ``afm --help`` lists the subcommands.

The face of the library: argv in, a command run, one line on a mistake (exit 2). Each
service keeps its own parser; ``afm NAME ...`` hands it the rest of the line."""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from pydantic import ValidationError

from afm_core.about import software_version
from afm_core.config import UserError, describe, input_file, output_folder
from afm_core.tidy import tidy
from services._sim_args import add_sim_params, progress_bars, sim_params

EPILOG = "Run 'afm COMMAND --help' for a command's options."


def print_json(x, indent: int = 2) -> None:
    print(json.dumps(tidy(x), indent=indent))


class UsageError(UserError):
    """A command line its parser refuses (an unknown flag, a value not among the
    choices or refused by the flag's type): ``prog`` is the command's."""

    def __init__(self, prog: str, message: str) -> None:
        super().__init__(f"{message}; see {prog} --help")
        self.prog = prog


def _refuse(parser: argparse.ArgumentParser, message: str):
    raise UsageError(parser.prog, message)


class Parser(argparse.ArgumentParser):
    """argparse, with a refused command line said on one line (UsageError) instead of
    the usage text and then the line; ``--help`` as ever."""

    def error(self, message: str):
        _refuse(self, message)


def check_args(parser: argparse.ArgumentParser, argv: Sequence[str]) -> None:
    """Parse ``argv`` as a service's own ``parser`` will, before the service is run:
    what it refuses (afm up's ``--preset`` and ``--record-raw``, checked by its parser
    before it starts anything) is a UsageError, one line."""
    parser.error = functools.partial(_refuse, parser)
    parser.parse_args(argv)


def _cmd_sim_sweep(args: argparse.Namespace) -> int:
    from afm_core.sim.sweep import run_sweep, sweep_omegas
    from afm_core.sim.truth import sweep_summary

    params = sim_params(args)
    scale = 1e3 / params.f0_hz if args.khz else 1.0
    omegas = sweep_omegas(args.start * scale, args.stop * scale, args.step * scale)
    n = len(omegas) * (2 if args.direction == "both" else 1)
    t = time.perf_counter()
    result = run_sweep(
        params,
        omegas,
        args.direction,
        args.points,
        method=args.method,
        progress=progress_bars(args.quiet)("sweep", n),
        transient_periods=args.transient_periods,
    )
    seconds = time.perf_counter() - t
    result.save(args.out)
    summary = sweep_summary(result)
    summary.update(out=str(args.out), seconds=round(seconds, 3), f0_hz=params.f0_hz)
    if args.plot:
        from afm_core.sim.plot import fig2

        summary["plot"] = str(fig2(result, args.plot, args.plot_y))
    print_json(summary)
    unresolved = int((result.period == 0).sum())
    if unresolved:
        print(f"warning: {unresolved} steps did not settle to a periodic orbit", file=sys.stderr)
    return 0


def _cmd_bench_sim(args: argparse.Namespace) -> int:
    from services.bench import bench_sim

    out = bench_sim(
        steps=args.steps,
        points_per_period=args.points,
        params=sim_params(args),
        baseline=not args.no_baseline,
        progress=progress_bars(args.quiet),
    )
    print(json.dumps(out, indent=2))
    return 0


def _group(sub, name: str, help: str):
    """A command that only holds subcommands (``afm sim ...``); returns their subparsers."""
    group = sub.add_parser(name, help=help, description=help, epilog=EPILOG)
    return group.add_subparsers(dest=f"{name}_command", metavar="SUBCOMMAND", required=True)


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


def _cmd_schemas(args: argparse.Namespace) -> int:
    from afm_core.messages import SCHEMA_DIR, write_schemas

    for path in write_schemas(args.write or SCHEMA_DIR):
        print(path)
    return 0


def _cmd_bench_model(args: argparse.Namespace) -> int:
    from afm_core.model.bench import bench_model

    sizes = ("default",) if args.quick else ("default", "paper")
    print(json.dumps(bench_model(sizes=sizes, threads=args.threads), indent=2))
    return 0


def _cmd_bench_record(args: argparse.Namespace) -> int:
    from replay.bench import bench_record

    out = bench_record(seconds=args.seconds, chunk=args.chunk, directory=args.dir)
    print(json.dumps(out, indent=2))
    return 0


def _cmd_inspect(args: argparse.Namespace) -> int:
    from replay.mcap_io import summarize

    input_file(args.file, "an MCAP recording", ".mcap")
    print_json(summarize(args.file))
    return 0


def _cmd_mcap_recover(args: argparse.Namespace) -> int:
    import dataclasses

    from replay.mcap_io import recover

    input_file(args.file, "an MCAP recording", ".mcap")
    out = args.out or args.file.removesuffix(".mcap") + ".recovered.mcap"
    print(json.dumps({"out": out, **dataclasses.asdict(recover(args.file, out))}, indent=2))
    return 0


def _cmd_bench_stream(args: argparse.Namespace) -> int:
    from services.bench import bench_stream

    print(json.dumps(bench_stream(seconds=args.seconds, chunk=args.chunk), indent=2))
    return 0


def _cmd_bench_pipeline(args: argparse.Namespace) -> int:
    import shlex

    from services.bench_pipeline import bench_pipeline

    out = bench_pipeline(
        seconds=args.soak or args.seconds,
        thin=args.thin,
        sample_rate_hz=args.sample_rate,
        chunk=args.chunk,
        inference=shlex.split(args.inference),
    )
    print(json.dumps(out, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="afm",
        description="ModeWatch: live recognition of modal interaction in tapping-mode AFM.",
        epilog=EPILOG,
    )
    parser.add_argument("--version", action="version", version=f"afm {software_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    sim_sub = _group(sub, "sim", "the three-mode cantilever simulator")
    sw = sim_sub.add_parser(
        "sweep",
        help="steady orbits over a forward/backward drive-frequency sweep",
        description="Compute steady-state orbits of Eq. (1) at every drive frequency of a "
        "sweep, each step continued from the previous one (hysteresis appears), and save "
        "orbits and truth to .npz. Frequencies are Omega = f / f0 unless --khz.",
    )
    add_sim_params(sw)
    sw.add_argument(
        "--start", type=float, default=0.97, help="first drive frequency (default: %(default)s)"
    )
    sw.add_argument(
        "--stop", type=float, default=1.07, help="last drive frequency (default: %(default)s)"
    )
    sw.add_argument(
        "--step", type=float, default=0.0005, help="frequency step (default: %(default)s)"
    )
    sw.add_argument(
        "--khz", action="store_true", help="--start/--stop/--step are in kHz, not Omega"
    )
    sw.add_argument(
        "--direction",
        choices=["forward", "backward", "both"],
        default="both",
        help="both = forward, then backward from where forward ended (default)",
    )
    sw.add_argument(
        "--points",
        type=int,
        default=1500,
        help="samples per drive period in the output (1500 = 250 MHz at 166 kHz; default)",
    )
    sw.add_argument(
        "--transient-periods",
        type=int,
        default=0,
        metavar="K",
        help="also record the first K periods after each frequency step (default: 0)",
    )
    sw.add_argument("--out", default="sweep.npz", help="output .npz (default: %(default)s)")
    sw.add_argument("--plot", metavar="FILE.png", help="draw the paper's Fig. 2 for this sweep")
    sw.add_argument(
        "--plot-y",
        choices=["min-deflection", "amplitude"],
        default="min-deflection",
        help="vertical axis of the plot (default: %(default)s)",
    )
    sw.add_argument(
        "--method",
        choices=["newton", "march"],
        default="newton",
        help="newton: Newton on the period map with time marching behind it (default); "
        "march: time marching only (slow reference)",
    )
    sw.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    sw.set_defaults(func=_cmd_sim_sweep)

    _add_services(sub)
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
    sc = sub.add_parser(
        "schemas",
        help="write the JSON Schema of every message (afm_core/schemas/ by default)",
        description="Regenerate the committed JSON Schemas from the message models.",
    )
    sc.add_argument("--write", metavar="DIR", help="write them here instead")
    sc.set_defaults(func=_cmd_schemas)
    bench_sub = _group(sub, "bench", "benchmarks, printed as JSON")
    bs = bench_sub.add_parser(
        "sim",
        help="time a forward-and-backward sweep (target: 200 steps at 1500 points in <= 30 s)",
        description="Times a 200-step forward-and-backward sweep at 1500 points a period, "
        "beside the same sweep by plain time marching, measured in the same run.",
    )
    add_sim_params(bs)
    bs.add_argument(
        "--steps",
        type=int,
        default=200,
        help="frequency steps per direction (default: %(default)s)",
    )
    bs.add_argument(
        "--points", type=int, default=1500, help="points per period (default: %(default)s)"
    )
    bs.add_argument("--no-baseline", action="store_true", help="skip the time-marching baseline")
    bs.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    bs.set_defaults(func=_cmd_bench_sim)
    bst = bench_sub.add_parser(
        "stream",
        help="emulator, featurizer and both over Zenoh, as ratios to 250 MS/s real time",
        description="(1) the emulator's generation rate alone, (2) emulator -> featurizer as "
        "two processes over Zenoh at --pace max, sustained, with loss counted, (3) the "
        "featurizer node alone; targets 2x, 1x and 2x real time.",
    )
    bst.add_argument(
        "--seconds",
        type=float,
        default=2.0,
        help="seconds of signal for the two-process run (default: %(default)s)",
    )
    bst.add_argument(
        "--chunk", type=int, default=262144, help="samples a chunk (default: %(default)s)"
    )
    bst.set_defaults(func=_cmd_bench_stream)
    bp = bench_sub.add_parser(
        "pipeline",
        help="raw chunk -> flags latency and analysed windows/s, three services at real time",
        description="fpga_sim -> featurizer -> inference over Zenoh at real-time pace: "
        "latency from a raw chunk's publish time to its Modes message at a subscriber "
        "(p50/p99), analysed windows/s; targets: the emulator at its rate with no "
        "overrun, p99 <= 20 ms, >= 1000 windows/s analysed, none dropped.",
    )
    bp.add_argument(
        "--seconds", type=float, default=8.0, help="seconds of signal (default: %(default)s)"
    )
    bp.add_argument(
        "--soak",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="a long run (e.g. 600): resident memory of every service at start and end, "
        "its peak and slope (reported on every run)",
    )
    bp.add_argument(
        "--thin", type=int, default=100, help="featurizer: one window every THIN periods"
    )
    bp.add_argument(
        "--sample-rate", type=float, default=250e6, help="ADC rate, Hz (default: %(default)s)"
    )
    bp.add_argument(
        "--chunk", type=int, default=262144, help="samples a chunk (default: %(default)s)"
    )
    bp.add_argument(
        "--inference",
        default="",
        metavar="ARGS",
        help="extra flags for the inference service, quoted: '--batch 64 --model m.ts'",
    )
    bp.set_defaults(func=_cmd_bench_pipeline)
    bm = bench_sub.add_parser(
        "model",
        help="QRNN windows/s for the default and paper sizes beside an LSTM and matmul GFLOP/s",
        description="Windows/s and ms per window at batch 1 and 32 for the default and paper "
        "QRNN (the shipped fo-pool choice and the scripted loop) and a same-size LSTM, with "
        "the QRNN's GFLOP/s beside a matmul's, measured in the same run.",
    )
    bm.add_argument("--threads", type=int, default=2, help="torch threads (default: %(default)s)")
    bm.add_argument("--quick", action="store_true", help="the default size only")
    bm.set_defaults(func=_cmd_bench_model)
    br = bench_sub.add_parser(
        "record",
        help="recorder MB/s for a 250 MS/s raw stream beside the disk's own write rate",
        description="A recorder process records --seconds of 250 MS/s raw chunks published "
        "over Zenoh (500 MB/s); its rate to a fsynced file and its loss, beside the disk's "
        "sequential write+fsync rate and the MCAP writer alone, in the same folder and run.",
    )
    br.add_argument("--seconds", type=float, default=4.0, help="stream length (default: 4)")
    br.add_argument("--chunk", type=int, default=262144, help="samples a chunk")
    br.add_argument("--dir", help="folder to test (default: the system's temporary folder)")
    br.set_defaults(func=_cmd_bench_record)
    ins = sub.add_parser(
        "inspect",
        help="an MCAP recording's topics, counts, rates, duration, sequence gaps, metadata",
        description="Reads every record (a crashed file up to its tear) and prints JSON.",
    )
    ins.add_argument("file", help="a .mcap file")
    ins.set_defaults(func=_cmd_inspect)
    mcap_sub = _group(sub, "mcap", "MCAP file tools")
    rc = mcap_sub.add_parser(
        "recover",
        help="salvage every complete record of a crashed recording into a valid file",
        description="Copies every message of every complete chunk of FILE (no footer, a torn "
        "last chunk) with its topic, schema, times and bytes into a finished MCAP file.",
    )
    rc.add_argument("file", help="the damaged .mcap")
    rc.add_argument("-o", "--out", help="output (default: FILE.recovered.mcap)")
    rc.set_defaults(func=_cmd_mcap_recover)
    sec_sub = _group(sub, "secure", "a secured network: TLS, users and access rules")
    si = sec_sub.add_parser(
        "init",
        help="make a CA, the router's TLS certificate, passwords and Zenoh config files",
        description="Writes into DIR: ca.pem, router.pem (+ keys), users.txt, router.json5 "
        "(TLS listener, users, access rules: 'instrument' may do everything on afm/**, "
        "'controller' may only subscribe to alerts and status and ask the read-only "
        "state, anyone else gets nothing), "
        "instrument.json5 and controller.json5 for the clients. Secrets are mode 0600.",
        epilog="Then: afm router -l tls/0.0.0.0:7447 -c DIR/router.json5 on the router host; "
        "every service with -m client -e tls/HOST:7447 -c DIR/instrument.json5; a controller "
        "with -c DIR/controller.json5. Or all on one machine: afm up --secure DIR.",
    )
    si.add_argument("dir", help="folder to write (made if missing)")
    si.add_argument(
        "--host",
        action="append",
        default=None,
        metavar="NAME",
        help="a name or address the router is reached by, repeatable; clients verify it "
        "(default: localhost and 127.0.0.1)",
    )
    si.add_argument(
        "--seen-at",
        metavar="PATH",
        help="the folder as the config files' readers see it, e.g. /secure where "
        "docker/compose.secure.yaml mounts it (default: DIR, absolute)",
    )
    si.add_argument("--force", action="store_true", help="remake an existing one (new passwords)")
    si.set_defaults(func=_cmd_secure_init)
    return parser


def _cmd_secure_init(args) -> int:
    from afm_core.security import DEFAULT_HOSTS, init_secure_dir

    try:
        hosts = tuple(args.host or DEFAULT_HOSTS)
        sd = init_secure_dir(args.dir, hosts, force=args.force, seen_at=args.seen_at)
    except FileExistsError as exc:
        print(f"afm secure init: error: {exc}", file=sys.stderr)
        return 1
    print(
        f"wrote {sd.path}: router {sd.router_config.name}, clients instrument.json5, "
        "controller.json5, CA ca.pem"
    )
    return 0


#: Services runnable as ``afm NAME ...`` (each also as ``python -m services.MODULE``);
#: their own parsers take the rest of the command line.
SERVICES = {
    "up": ("services.up", "the live pipeline on one Zenoh network: fpga-sim to inference"),
    "fpga-sim": ("services.fpga_sim", "the simulated FPGA: raw chunks, truth, control"),
    "featurizer": ("services.featurizer", "ring-buffer featurizer: periods and windows"),
    "inference": ("services.inference", "QRNN inference: forecasts, mode flags, alerts"),
    "alerts": ("services.alerts", "print mode alerts, a line each (a controller's view)"),
    "foxglove": (
        "services.foxglove",
        "serve the live instrument to the Foxglove app (WebSocket, ws://localhost:8765)",
    ),
    "record": ("services.recorder", "record afm/<instrument>/** to rotating MCAP files"),
    "router": ("services.router", "a Zenoh router for machines without zenohd (scale-out)"),
    "replay": ("services.replay", "republish an MCAP recording with its original timing"),
    "analyze": (
        "replay.analyze",
        "re-run featurizer and inference offline on a recording: flags, alerts, speed, "
        "F1/AUC against truth, agreement with the live flags",
    ),
    "report": (
        "replay.report",
        "figures of a recording as PNG and one HTML page: frequency response with flags, "
        "orbits, hidden units, alert timeline",
    ),
}


def _add_services(sub) -> None:
    for name, (_, help) in SERVICES.items():
        sub.add_parser(name, help=help, add_help=False)


def _one_line(exc: Exception) -> str:
    if isinstance(exc, ValidationError):
        return describe(exc)
    return "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())


def _command(args: argparse.Namespace) -> str:
    """``sim sweep`` of ``afm sim sweep ...``."""
    return " ".join(filter(None, (args.command, getattr(args, f"{args.command}_command", None))))


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command. A mistake in what it was given (UserError; a ValueError of a
    built-in command's library) is one line, ``afm COMMAND: error: ...``, exit 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and argv[0] in SERVICES else ""
    try:
        if command:
            import importlib

            module = importlib.import_module(SERVICES[command][0])
            check_args(module.build_parser(), argv[1:])
            return module.cli(argv[1:])
        args = build_parser().parse_args(argv)
        command = _command(args)
        try:
            return int(args.func(args) or 0)
        except UserError:
            raise
        except ValueError as exc:  # what the library refuses a caller (a step <= 0, ...)
            raise UserError(_one_line(exc)) from None
    except UserError as exc:
        prog = exc.prog if isinstance(exc, UsageError) else f"afm {command}".strip()
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("afm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
