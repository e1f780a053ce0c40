"""`obfn-sil`: software-in-the-loop runs.

    obfn-sil paper --case all --out out/paper     the paper's campaign, in process (issue 3)
    obfn-sil up --lockstep --sensors perfect      plant and autopilot as two processes (issue 5)
    obfn-sil run scenarios/suite/hold_current.toml one scenario, pass/fail per expectation (issue 8)
    obfn-sil demo --out out/demo                   PPATC against ATC over the full SIL (issue 8)
    obfn-sil feasibility --out out/feasibility     the tightest funnel held against lag, delay, rate (issue 16)
    obfn-sil montecarlo spec.toml --out out/mc     a campaign of batched runs on Dask (issue 18)
    obfn-sil fleet --grid 10x10 --spacing 5 --out out/fleet   a survey deployment (issue 18)

Each subcommand module adds its own arguments and returns an exit code; nothing here exits the
interpreter but `main`.
"""

from __future__ import annotations

import argparse
import sys
from types import ModuleType

from sil_plant import sil_up
from sil_plant.experiments import demo, feasibility, paper_cli
from sil_plant.scenarios import scenario_runner


def subcommands() -> tuple[tuple[str, ModuleType, str], ...]:
    """(name, module, help) of each subcommand; each module has `add_arguments(parser)` and
    `main(args) -> int`, and its docstring is the subcommand's description."""
    from sil_plant.fleet import deploy, montecarlo  # the fleet's (issue 18): Dask, imported here

    return (
        ("paper", paper_cli, "reproduce the paper's simulation campaign in process"),
        ("up", sil_up, "start plant and autopilot as processes, on links of their own"),
        ("run", scenario_runner, "run one scenario file and judge its expectations"),
        ("demo", demo, "the paper's spiral with the abrupt fault, PPATC then ATC, over MAVLink"),
        (
            "feasibility",
            feasibility,
            "tightest ρ∞ held against thruster lag, state delay, sensors, loop rate",
        ),
        ("montecarlo", montecarlo, "a Monte Carlo campaign of batched runs on Dask (resumable)"),
        ("fleet", deploy, "a survey deployment: a grid of nodes flown in one batch"),
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="obfn-sil",
        description="OBFN software-in-the-loop: the paper's campaign and plant+autopilot runs.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example:\n  obfn-sil paper --case abrupt --out out/paper",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module, help_text in subcommands():
        p = sub.add_parser(
            name,
            help=help_text,
            description=module.__doc__,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(p)
        p.set_defaults(func=module.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
