"""``afm sim``: the three-mode cantilever simulator's commands (``afm sim sweep``), the
parser beside what it runs, in this process."""

from __future__ import annotations

import argparse
import sys
import time

from services._sim_args import add_sim_params, progress_bars, sim_params
from services.commands import group, print_json


def add(sub) -> None:
    """``afm sim`` and its subcommands, on the top-level subparsers ``sub``."""
    _add_sweep(group(sub, "sim", "the three-mode cantilever simulator"))


def _add_sweep(sim_sub) -> None:
    """``afm sim sweep``."""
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
