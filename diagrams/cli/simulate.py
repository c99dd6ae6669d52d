"""`lapclip simulate` and `lapclip diagram`: the main job and the diagram picture."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from lapclip.diagrams.scenario import LoadScenario, Scenario


def add_common_scenario_arguments(parser: argparse.ArgumentParser, default: str = "Sim") -> None:
    parser.add_argument("--scenario", default=default,
                        help=f"named scenario in models/scenarios.yaml (default {default})")
    parser.add_argument("--scenario-file", default=None, help="another scenarios YAML file")
    parser.add_argument("--set", dest="scenario_text", default=None,
                        help="inline YAML override, e.g. '{phantom: {seed: 3}}'")
    parser.add_argument("--phantom-seed", type=int, default=None, help="seed of the procedural phantom")
    parser.add_argument("--phantom", dest="phantom_dir", default=None,
                        help="a phantom directory (phantom.json + meshes) instead of a procedural one")


def scenario_from_args(args) -> Scenario:
    scenario = LoadScenario(filename=args.scenario_file, scenario_name=args.scenario, data=args.scenario_text)
    if getattr(args, "phantom_seed", None) is not None:
        scenario.phantom.seed = int(args.phantom_seed)
    if getattr(args, "phantom_dir", None):
        path = Path(args.phantom_dir)
        if not (path / "phantom.json").is_file():
            raise FileNotFoundError(f"no phantom.json in {path}")
        scenario.phantom.directory = str(path)
    return scenario


RUN_OUTPUTS = ("report.json", "log.mcap", "replay.html", "summary.json")


class OutDirError(ValueError):
    """--out holds an earlier run and --overwrite was not given."""


def writable_dir(out: str | Path) -> Path:
    """Creates a folder for a single output file (bench JSON, diagram SVG) and checks it is writable;
    what else is in it is left alone."""
    path = Path(out)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".lapclip-write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise PermissionError(f"cannot write to {path}: {e.strerror or e}") from None
    return path


def prepare_out_dir(out: str | Path, overwrite: bool = False) -> Path:
    """Creates --out and checks it is writable; refuses a non-empty folder unless ``overwrite``.

    With ``overwrite`` the earlier run's outputs (report.json, log.mcap, replay.html, summary.json and
    the phantom_<seed>/ folders of --phantoms) are removed first, so a new run, even one killed early,
    never leaves an old report beside a new log.
    """
    import shutil

    path = Path(out)
    if path.is_dir() and any(path.iterdir()):
        if not overwrite:
            raise OutDirError(f"--out {path} is not empty (an earlier run?); choose another folder or add "
                              "--overwrite to replace it")
        for name in RUN_OUTPUTS:
            (path / name).unlink(missing_ok=True)
        for sub in path.glob("phantom_*"):
            if sub.is_dir():
                shutil.rmtree(sub)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".lapclip-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise PermissionError(f"cannot write to --out {path}: {e.strerror or e}") from None
    return path


def add_simulate_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_scenario_arguments(parser)
    parser.add_argument("--phantoms", type=int, default=1,
                        help="run this many novel phantoms (seeds phantom-seed, +1, ...) and summarize")
    parser.add_argument("--out", default="out/simulate", help="output directory (default out/simulate); "
                        "must be empty unless --overwrite")
    parser.add_argument("--overwrite", action="store_true", help="replace the run already in --out")
    parser.add_argument("--operator", choices=("scripted", "terminal", "meshcat"), default=None,
                        help="who approves: the scenario's (default), the terminal, or buttons in the "
                             "Meshcat page (prints its URL and waits, at wall-clock rate)")
    parser.add_argument("--meshcat", action="store_true", help="serve the live Meshcat view")


def run_simulate(args) -> int:
    """Exit codes (diagrams/exitcodes.py): 0 completed, every clip succeeded; 2 not completed (fault,
    abort, interrupt, timeout); 3 completed with failed or skipped clips; 1 a user mistake."""
    from lapclip.diagrams.cli.exitcodes import EXIT_NOT_COMPLETED, procedure_exit_code

    scenario = scenario_from_args(args)
    if scenario.station == "hardware":
        raise ValueError(f"scenario '{args.scenario}' drives the real arm (station: hardware): use "
                         "`lapclip run`, not `lapclip simulate`")
    if args.phantoms < 1:
        raise ValueError(f"--phantoms must be >= 1, got {args.phantoms}")
    if args.operator:
        scenario.operator.kind = args.operator
    out = prepare_out_dir(args.out, overwrite=args.overwrite)
    from lapclip.diagrams.procedure import RunProcedure, RunProcedures

    meshcat = None
    if args.meshcat:
        from pydrake.geometry import StartMeshcat

        meshcat = StartMeshcat()
        print(f"Meshcat: {meshcat.web_url()}")
    if args.phantoms > 1:
        summary = RunProcedures(scenario, n_phantoms=args.phantoms, out_dir=out, meshcat=meshcat)
        codes = [procedure_exit_code(s, 1, 1) for s in summary["statuses"]]
        if any(codes):
            return EXIT_NOT_COMPLETED
        return procedure_exit_code("completed", summary["success_count"], summary["clip_count"])
    report = RunProcedure(scenario, out_dir=out, meshcat=meshcat)
    return procedure_exit_code(report["status"], report["success_count"], report["clip_count"])


def add_diagram_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_scenario_arguments(parser)
    parser.add_argument("--svg", required=True, help="write the picture to this SVG file")
    parser.add_argument("--station-only", action="store_true", help="draw only the station")
    parser.add_argument("--depth", type=int, default=1, help="how many levels of sub-diagrams to expand")


def run_diagram(args) -> int:
    import shutil
    import subprocess

    scenario = scenario_from_args(args)
    if shutil.which("dot") is None:
        raise RuntimeError("graphviz's `dot` is not installed (apt-get install graphviz)")
    if args.station_only:
        from lapclip.diagrams.station import MakeStation

        diagram = MakeStation(scenario)
    else:
        from lapclip.diagrams.procedure import MakeClipPositioningDiagram

        diagram = MakeClipPositioningDiagram(scenario).diagram
    dot = diagram.GetGraphvizString(max_depth=args.depth)
    out = Path(args.svg)
    writable_dir(out.parent if str(out.parent) else ".")
    svg = subprocess.run(["dot", "-Tsvg"], input=dot.encode(), capture_output=True, check=True).stdout
    out.write_bytes(svg)
    print(f"wrote {out} ({len(svg) // 1024} KB)")
    return 0
