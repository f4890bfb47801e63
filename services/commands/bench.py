"""``afm bench``: the benchmarks (simulator, stream, pipeline, model, recorder), each
parser beside what it runs; every one prints JSON."""

from __future__ import annotations

import argparse
import json

from services._sim_args import add_sim_params, progress_bars, sim_params
from services.commands import group


def add(sub) -> None:
    """``afm bench`` and its subcommands, on the top-level subparsers ``sub``."""
    bench_sub = group(sub, "bench", "benchmarks, printed as JSON")
    for add_bench in (_add_sim, _add_stream, _add_pipeline, _add_model, _add_record, _add_hold):
        add_bench(bench_sub)


def _add_sim(bench_sub) -> None:
    """``afm bench sim``."""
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


def _add_stream(bench_sub) -> None:
    """``afm bench stream``."""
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


def _cmd_bench_stream(args: argparse.Namespace) -> int:
    from services.bench import bench_stream

    print(json.dumps(bench_stream(seconds=args.seconds, chunk=args.chunk), indent=2))
    return 0


def _add_pipeline(bench_sub) -> None:
    """``afm bench pipeline``."""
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


def _add_model(bench_sub) -> None:
    """``afm bench model``."""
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


def _cmd_bench_model(args: argparse.Namespace) -> int:
    from afm_core.model.bench import bench_model

    sizes = ("default",) if args.quick else ("default", "paper")
    print(json.dumps(bench_model(sizes=sizes, threads=args.threads), indent=2))
    return 0


def _add_record(bench_sub) -> None:
    """``afm bench record``."""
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


def _cmd_bench_record(args: argparse.Namespace) -> int:
    from replay.bench import bench_record

    out = bench_record(seconds=args.seconds, chunk=args.chunk, directory=args.dir)
    print(json.dumps(out, indent=2))
    return 0


def _add_hold(bench_sub) -> None:
    """``afm bench hold``."""
    bh = bench_sub.add_parser(
        "hold",
        help="the hold controller on a two-material sample against a fixed drive frequency",
        description="Scan a two-material sample (stiff 11 GPa, soft 2 GPa) twice in one "
        "process on the sample clock: with afm hold's controller closing the loop (its "
        "requests in force from the next chunk) and at the fixed frequency best for the "
        "first material; the second frame is scored against the truth. Prints the "
        "fraction of pixels with the mode active (and the best any fixed frequency "
        "does), the time to re-acquire after each boundary, and the 6th-harmonic map's "
        "contrast (AUC against the materials). The sample's orbits and transitions take "
        "about 15 s to compute.",
    )
    bh.add_argument("--mode", type=int, choices=(2, 3), default=2, help="(default: 2)")
    bh.add_argument(
        "--pixels", type=int, nargs=2, default=(16, 4), metavar=("COLUMNS", "LINES"),
        help="the raster (default: 16 4)",
    )  # fmt: skip
    bh.add_argument(
        "--pixel-ms", type=float, default=4.0, help="dwell a pixel, ms (default: %(default)s)"
    )
    bh.add_argument(
        "--pattern",
        choices=("halves", "stripes", "disc"),
        default="halves",
        help="the map (default: %(default)s)",
    )
    bh.add_argument(
        "--snr-db", type=float, default=40.0, help="noise, dB (40: 1 %%; default: %(default)s)"
    )
    bh.add_argument(
        "--latency-chunks",
        type=int,
        default=0,
        help="chunks a request waits before it is answered, beyond the one it is in force "
        "after (a slower loop; default: %(default)s)",
    )
    bh.add_argument("--seed", type=int, default=0, help="noise seed (default: %(default)s)")
    bh.add_argument(
        "--figure",
        metavar="PNG",
        help="also draw the sample's bands and both drive traces (docs/hold.png)",
    )
    bh.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    bh.set_defaults(func=_cmd_bench_hold)


def _cmd_bench_hold(args: argparse.Namespace) -> int:
    from services._sim_args import progress_bars
    from services.bench_hold import bench_hold, scan_work_of

    out = bench_hold(
        mode=args.mode,
        pixels=tuple(args.pixels),
        pixel_s=args.pixel_ms / 1e3,
        snr_db=args.snr_db,
        pattern=args.pattern,
        latency_chunks=args.latency_chunks,
        seed=args.seed,
        progress=progress_bars(args.quiet)("orbits and transitions", scan_work_of()),
        figure_path=args.figure,
    )
    print(json.dumps(out, indent=2))
    return 0
