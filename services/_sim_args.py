"""What the commands that simulate share (``afm fpga-sim``, ``afm sim sweep``, ``afm bench
sim``, ``afm train``, ``afm eval``): the flags that choose the simulator's parameters, and
progress bars on stderr while orbits are computed. Only the parameters' vocabulary
(:mod:`afm_core.sim.params`, pydantic) is imported here, not the physics."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from afm_core.config import layered


def progress_bars(quiet: bool) -> Callable[[str, int], Callable[[int], None] | None]:
    """A factory of tqdm progress callbacks on stderr (silent with --quiet)."""

    def make(label: str, total: int) -> Callable[[int], None] | None:
        if quiet:
            return None
        from tqdm import tqdm

        bar = tqdm(total=total, desc=label, unit="step", file=sys.stderr, leave=False)

        def update(n: int) -> None:
            bar.update(n)
            if bar.n >= bar.total:
                bar.close()

        return update

    return make


def add_sim_params(p: argparse.ArgumentParser, config_flag: str = "--config") -> None:
    """The flags that choose simulator parameters, shared by every command that simulates.

    Services spell the TOML flag ``--sim-config``: their ``-c/--config`` is Zenoh's."""
    from afm_core.sim.params import PRESETS

    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="dataset1",
        help="parameter preset (paper Fig. 2): dataset1 K2=39.739 K3=294, "
        "dataset2 K2=37.739 K3=300 (default: %(default)s)",
    )
    p.add_argument(
        config_flag,
        dest="sim_config",
        metavar="FILE.toml",
        help="TOML file of parameters ([sim] table or top level)",
    )
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override one parameter, repeatable: y=0.0041, K2=37.7, Q=300,600,900, "
        "modulus_gpa=1.1, tip_sample=false",
    )
    p.add_argument(
        "--y", type=float, help="drive amplitude in gaps (default: the preset's largest)"
    )


def sim_params(args: argparse.Namespace):
    from afm_core.sim.params import SimParams, preset

    sets = list(args.sets) + ([f"y={args.y}"] if args.y is not None else [])
    return layered(SimParams, preset(args.preset), args.sim_config, sets, table="sim")
