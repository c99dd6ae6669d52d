"""The `lapclip` command line.

Each command lives in the module that does the work: the module provides
``add_<name>_arguments(parser)`` and ``run_<name>(args) -> int``. Modules are imported only when their
command runs, so `lapclip --help` is instant and a command does not pay for torch unless it needs it.

User mistakes (unknown scenario, missing file, bad YAML, unwritable --out, bad arguments, ...) end with
one line on stderr and exit code 1; the codes of every command are in diagrams/exitcodes.py and the
README. Set LAPCLIP_DEBUG=1 to see the traceback of any error.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from lapclip.diagrams.cli.errors import UserError, report
from lapclip.diagrams.cli.exitcodes import EXIT_NOT_COMPLETED, EXIT_USER_ERROR
from lapclip.diagrams.cli.signals import INTERRUPTS
from lapclip.systems.allocator import keep_freed_memory

# numpy's OpenBLAS threads spin after each call and steal the cores from torch's threads: with them,
# perception (preprocess + segment + localize) measured 208-217 ms, single-threaded 164-171 ms on the
# 2-core machine. Set before numpy loads; an explicit setting in the environment wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# name -> (module, function suffix, one-line help)
COMMANDS = {
    "simulate": ("lapclip.diagrams.cli.simulate", "simulate",
                 "run the whole clipping procedure in simulation (report.json, log.mcap, replay.html)"),
    "run": ("lapclip.diagrams.cli.run", "run",
            "run the same diagram against the real arm (hardware station, wall clock, LCM)"),
    "driver": ("lapclip.diagrams.cli.driver", "driver",
               "the robot-side driver: drake-franka-driver's LCM contract over franka-rs (optional extra)"),
    "scenario": ("lapclip.diagrams.cli", "scenario", "list scenarios or print one fully resolved"),
    "diagram": ("lapclip.diagrams.cli.simulate", "diagram", "draw the diagram (or the station) as SVG"),
    "phantom": ("lapclip.diagrams.cli.phantom", "phantom",
                "write one procedural phantom directory (phantom.json + meshes) for --phantom DIR"),
    "generate": ("lapclip.diagrams.cli.generate", "generate", "generate synthetic or phantom point-cloud datasets"),
    "import-real": ("lapclip.diagrams.cli.import_real", "import_real",
                    "import real recordings (PLY/PCD + per-target segments) as samples"),
    "train": ("lapclip.diagrams.cli.train", "train", "pre-train or fine-tune the segmentation network"),
    "ablate": ("lapclip.diagrams.cli.ablate", "ablate",
               "re-run the seed paper's ablation tables (mean and 95 %% interval)"),
    "evaluate": ("lapclip.diagrams.cli.evaluate", "evaluate", "perception metrics on a dataset (JSON)"),
    "lofo": ("lapclip.diagrams.cli.lofo", "lofo",
             "leave-one-family-out: zero-shot and N-cloud fine-tuning figures on held-out phantom families (JSON)"),
    "bench": ("lapclip.diagrams.cli.bench", "bench", "measure the speed figures (JSON)"),
    "replay": ("lapclip.diagrams.cli.replay", "replay", "re-run perception on a recorded log and compare"),
    "repair-log": ("lapclip.diagrams.cli.repair_log", "repair_log",
                   "make an interrupted run's MCAP log complete and indexed again"),
    "calibrate": ("lapclip.diagrams.cli.calibrate", "calibrate", "camera-to-world transform X_WC from point pairs"),
    "reach": ("lapclip.diagrams.cli.reach", "reach", "which typical clip targets plan through the trocar"),
}


# The commands whose Ctrl-C / SIGTERM is held back during their set-up and then ends them with a report.
HOLD_SIGNALS = ("simulate", "run")


class _Parser(argparse.ArgumentParser):
    """argparse with the project's exit code for a usage mistake (1, not argparse's 2), in one line."""

    def error(self, message):
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def add_scenario_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--print", dest="name", metavar="NAME", help="print this scenario, resolved")
    parser.add_argument("--file", default=None, help="scenarios YAML (default: the shipped models/scenarios.yaml)")
    parser.add_argument("--set", dest="data", default=None, help="inline YAML override, e.g. '{phantom: {seed: 3}}'")


def run_scenario(args) -> int:
    from lapclip.diagrams.scenario import SCENARIOS_FILE, DumpScenario, LoadScenario, ScenarioNames

    if args.name is None:
        for name in ScenarioNames(args.file or SCENARIOS_FILE):
            print(name)
        return 0
    print(DumpScenario(LoadScenario(filename=args.file, scenario_name=args.name, data=args.data)), end="")
    return 0


def _parser(command: str | None) -> argparse.ArgumentParser:
    parser = _Parser(
        prog="lapclip", description="Autonomous clip positioning for laparoscopic cholecystectomy (Drake).",
        epilog="Run `lapclip COMMAND --help` for a command's options.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, suffix, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            mod = importlib.import_module(module)
            getattr(mod, f"add_{suffix}_arguments")(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    if command is not None and command not in COMMANDS:
        return report(None, UserError(f"unknown command '{command}' (choose from {', '.join(COMMANDS)})"))
    args = None
    held = command in HOLD_SIGNALS
    if held:   # from the first instant: a signal during the set-up still gets its report (signals.py)
        INTERRUPTS.install(hold=True)
    try:
        parser = _parser(command)
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 0
        module, suffix, _ = COMMANDS[args.command]
        keep_freed_memory()  # before the command's first big allocation (systems/allocator.py)
        return int(getattr(importlib.import_module(module), f"run_{suffix}")(args) or 0)
    except KeyboardInterrupt:
        print("lapclip: interrupted", file=sys.stderr)
        return EXIT_NOT_COMPLETED
    except SystemExit:
        raise
    except Exception as e:  # One clear line for the user; the traceback on request.
        if os.environ.get("LAPCLIP_DEBUG"):
            raise
        return report(args.command if args is not None else None, e)
    finally:
        if held:
            INTERRUPTS.uninstall()
