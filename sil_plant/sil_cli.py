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

from sil_plant import demo, feasibility, paper_cli, scenario_runner, sil_up


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="obfn-sil",
        description="OBFN software-in-the-loop: the paper's campaign and plant+autopilot runs.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example:\n  obfn-sil paper --case abrupt --out out/paper",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    paper = sub.add_parser(
        "paper",
        help="reproduce the paper's simulation campaign in process",
        description=paper_cli.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    paper_cli.add_arguments(paper)
    paper.set_defaults(func=paper_cli.main)
    up = sub.add_parser(
        "up",
        help="start plant and autopilot as processes, on links of their own",
        description=sil_up.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sil_up.add_arguments(up)
    up.set_defaults(func=sil_up.main)
    run = sub.add_parser(
        "run",
        help="run one scenario file and judge its expectations",
        description=scenario_runner.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    scenario_runner.add_arguments(run)
    run.set_defaults(func=scenario_runner.main)
    demo_p = sub.add_parser(
        "demo",
        help="the paper's spiral with the abrupt fault, PPATC then ATC, over MAVLink",
        description=demo.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    demo.add_arguments(demo_p)
    demo_p.set_defaults(func=demo.main)
    feas = sub.add_parser(
        "feasibility",
        help="tightest ρ∞ held against thruster lag, state delay, sensors, loop rate",
        description=feasibility.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    feasibility.add_arguments(feas)
    feas.set_defaults(func=feasibility.main)
    from sil_plant.fleet import deploy, montecarlo  # the fleet's (issue 18)

    mc = sub.add_parser(
        "montecarlo",
        help="a Monte Carlo campaign of batched runs on Dask (resumable)",
        description=montecarlo.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    montecarlo.add_arguments(mc)
    mc.set_defaults(func=montecarlo.main)
    fleet_p = sub.add_parser(
        "fleet",
        help="a survey deployment: a grid of nodes flown in one batch",
        description=deploy.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    deploy.add_arguments(fleet_p)
    fleet_p.set_defaults(func=deploy.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
