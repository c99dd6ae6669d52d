"""`lapclip simulate` and `lapclip diagram`: the main job and the diagram picture."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from lapclip.diagrams.cli.errors import user_errors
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


# What one procedure writes into its folder (diagrams/procedure.py RunProcedure); with --phantoms N each
# phantom's go to phantom_<seed>/ beside summary.json.
RUN_OUTPUTS = ("report.json", "log.mcap", ".log.mcap.repair-tmp", "replay.html")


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


def run_files(scenario: Scenario, n_phantoms: int = 1, hardware: bool = False) -> list[str]:
    """The files a `simulate` / `run` writes into --out (the manifest's list, diagrams/cli/outputs.py)."""
    if hardware:
        return [*RUN_OUTPUTS, "driver.json"]
    if n_phantoms <= 1:
        return list(RUN_OUTPUTS)
    seeds = [scenario.phantom.seed + k for k in range(n_phantoms)]
    return ["summary.json"] + [f"phantom_{s}/{name}" for s in seeds for name in RUN_OUTPUTS]


def run_inputs(scenario: Scenario) -> list[str]:
    """The files and folders a run reads, which an --overwrite never removes."""
    from lapclip.systems.segmenter.segmenter import resolve_weights

    paths = [scenario.phantom.directory, scenario.hardware.cloud_dir, scenario.hardware.contract.key_file]
    if not scenario.segmenter.use_ground_truth and scenario.segmenter.weights:
        paths.append(str(resolve_weights(scenario.segmenter.weights)))
    return [p for p in paths if p]


def check_run_inputs(scenario: Scenario) -> None:
    """What the build would find missing, found before --out is touched: the weights and the phantom."""
    from lapclip.systems.segmenter.segmenter import resolve_weights

    seg = scenario.segmenter
    if not seg.use_ground_truth and seg.weights and not resolve_weights(seg.weights).is_file():
        raise FileNotFoundError(f"segmenter.weights: no checkpoint {resolve_weights(seg.weights)}")
    if scenario.phantom.directory and not (Path(scenario.phantom.directory) / "phantom.json").is_file():
        raise FileNotFoundError(f"phantom.directory: no phantom.json in {scenario.phantom.directory}")


def prepare_out_dir(out: str | Path, overwrite: bool = False, *, files=RUN_OUTPUTS, inputs=(),
                    command: str = "simulate") -> Path:
    """Checks and commits --out in one step (diagrams/cli/outputs.py, ``OutputPlan``): refuses a non-empty
    folder unless ``overwrite``; with it removes only what the earlier run's manifest lists, never an
    input, never a folder it did not make. Raises OutDirError / PermissionError (one line)."""
    from lapclip.diagrams.cli.errors import UserError
    from lapclip.diagrams.cli.outputs import OutputPlan

    try:
        return OutputPlan(out, files, command=command, overwrite=overwrite, inputs=inputs).check().commit()
    except UserError as e:
        raise OutDirError(str(e)) from None


def write_interrupted(out: Path, scenario: Scenario, *, wall_s: float, n_phantoms: int = 1,
                      hardware: bool = False) -> None:
    """After a signal that came before the procedure wrote its own: an interrupted report.json (or
    summary.json) and a readable log.mcap (the run's own, repaired, or one holding the scenario)."""
    import json

    from lapclip.diagrams.scenario import DumpScenario

    if n_phantoms > 1:
        if not (out / "summary.json").exists():
            summary = {"phantom_seeds": [], "statuses": ["interrupted"] + ["not run"] * (n_phantoms - 1),
                       "success_count": 0, "clip_count": 0, "reacquisitions": 0, "lateral_errors_mm": [],
                       "wall_s": wall_s, "sim_s": 0.0}
            (out / "summary.json").write_text(json.dumps(summary, indent=2))
        return
    if not (out / "report.json").exists():
        report = {"clips": [], "success_count": 0, "closed_count": 0, "ground_truth": not hardware,
                  "clip_count": 0, "wall_s": wall_s, "sim_s": 0.0,
                  "phantom_seed": None if scenario.phantom.directory else int(scenario.phantom.seed),
                  "status": "interrupted"}
        (out / "report.json").write_text(json.dumps(report, indent=2))
    log = out / "log.mcap"
    try:
        from lapclip.systems.logger.reader import is_mcap, log_is_complete

        if log.is_file() and log.stat().st_size > 0 and is_mcap(log):
            from lapclip.systems.logger.mcap_log import repair_log

            if not log_is_complete(log):
                repair_log(log)
        else:   # none yet, or not even its header: one that holds the scenario
            from lapclip.systems.logger.mcap_log import McapLog

            with McapLog(log) as mlog:
                mlog.log_scenario(0.0, DumpScenario(scenario))
    except (OSError, ValueError) as e:
        print(f"lapclip: the log could not be completed: {e}", flush=True)


def add_simulate_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_scenario_arguments(parser)
    parser.add_argument("--phantoms", type=int, default=1,
                        help="run this many novel phantoms (seeds phantom-seed, +1, ...) and summarize")
    parser.add_argument("--out", default="out/simulate", help="output directory (default out/simulate); "
                        "must be empty unless --overwrite")
    parser.add_argument("--overwrite", action="store_true", help="replace the run already in --out")
    parser.add_argument("--operator", choices=("scripted", "terminal", "page", "meshcat"), default=None,
                        help="who approves: the scenario's (default), the terminal, the operator's page (prints "
                             "its URL and waits, at wall-clock rate), or the minimal buttons in the Meshcat page")
    add_listen_argument(parser)
    parser.add_argument("--meshcat", action="store_true", help="serve the live Meshcat view (on this machine only)")


def add_listen_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", default=None, metavar="IFACE_OR_ADDRESS",
                        help="with --operator page: open the page (and the Meshcat view) on this interface or "
                             "address, not only this machine's loopback; the page then requires the token "
                             "printed in its URL")


def apply_listen(args, scenario: Scenario) -> None:
    """--listen: the page's opt-in beyond loopback (operator.listen, allow_remote); only with the page."""
    if args.listen is None:
        return
    if scenario.operator.kind != "page":
        raise ValueError("--listen opens the operator's page beyond this machine: use it with --operator page "
                         "(the Meshcat page has no access control)")
    from lapclip.systems.operator.station.access import resolve_listen

    resolve_listen(args.listen)  # a bad name ends here, before anything is written
    scenario.operator.listen, scenario.operator.allow_remote = str(args.listen), True


def start_page(scenario: Scenario, meshcat=None):
    """With operator kind "page": the served page's operator and its Meshcat, else (None, meshcat)."""
    if scenario.operator.kind != "page":
        return None, meshcat
    from lapclip.diagrams.scenario import X_WR
    from lapclip.systems.operator.station.web_operator import serve_page

    return serve_page(scenario.operator, meshcat=meshcat, p_WR=X_WR(scenario).translation(),
                      limit_s=scenario.simulation_duration)


@user_errors("simulate", ValueError, OSError)
def run_simulate(args) -> int:
    """Exit codes (diagrams/exitcodes.py): 0 completed, every clip succeeded; 2 not completed (fault,
    abort, interrupt, timeout); 3 completed with failed or skipped clips; 1 a user mistake (nothing
    written). Ctrl-C / SIGTERM at any moment after the checks: report.json says interrupted."""
    from lapclip.diagrams.cli.exitcodes import EXIT_NOT_COMPLETED, procedure_exit_code
    from lapclip.diagrams.cli.outputs import OutputPlan
    from lapclip.diagrams.cli.signals import INTERRUPTS

    scenario = scenario_from_args(args)
    if scenario.station == "hardware":
        raise ValueError(f"scenario '{args.scenario}' drives the real arm (station: hardware): use "
                         "`lapclip run`, not `lapclip simulate`")
    if args.phantoms < 1:
        raise ValueError(f"--phantoms must be >= 1, got {args.phantoms}")
    if args.operator:
        scenario.operator.kind = args.operator
    apply_listen(args, scenario)
    if scenario.operator.kind == "page" and args.phantoms > 1:
        raise ValueError("--operator page runs one phantom at a time (leave out --phantoms)")
    check_run_inputs(scenario)
    # Only now, the run validated, does --overwrite remove the earlier run (its manifest's files only).
    plan = OutputPlan(args.out, run_files(scenario, args.phantoms), command="simulate", overwrite=args.overwrite,
                      inputs=run_inputs(scenario)).check()
    meshcat = None
    if args.meshcat:
        from lapclip.systems.operator.station.access import meshcat_host, start_meshcat

        meshcat = start_meshcat(meshcat_host(scenario.operator))
        print(f"Meshcat: {meshcat.web_url()}")
    page, meshcat = start_page(scenario, meshcat)  # (a port in use is refused here, before --out is touched)
    out = plan.commit()
    wall0 = time.perf_counter()
    report = None
    try:
        INTERRUPTS.arm()   # a signal during the set-up above ends the run here, with its report
        from lapclip.diagrams.procedure import RunProcedure, RunProcedures
        if args.phantoms > 1:
            summary = RunProcedures(scenario, n_phantoms=args.phantoms, out_dir=out, meshcat=meshcat,
                                    interrupted=INTERRUPTS.pending)
            codes = [procedure_exit_code(s, 1, 1) for s in summary["statuses"]]
            if any(codes):
                return EXIT_NOT_COMPLETED
            return procedure_exit_code("completed", summary["success_count"], summary["clip_count"])
        report = RunProcedure(scenario, out_dir=out, meshcat=meshcat, operator=page,
                              realtime_rate=1.0 if page is not None else None, interrupted=INTERRUPTS.pending)
    except KeyboardInterrupt:
        write_interrupted(out, scenario, wall_s=time.perf_counter() - wall0, n_phantoms=args.phantoms)
        print("lapclip simulate: interrupted (report.json: interrupted)", flush=True)
        return EXIT_NOT_COMPLETED
    finally:
        if page is not None:
            page.close(report["status"] if report else "interrupted")
    return procedure_exit_code(report["status"], report["success_count"], report["clip_count"])


def add_diagram_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_scenario_arguments(parser)
    parser.add_argument("--svg", required=True, help="write the picture to this SVG file")
    parser.add_argument("--station-only", action="store_true", help="draw only the station")
    parser.add_argument("--depth", type=int, default=1, help="how many levels of sub-diagrams to expand")


@user_errors("diagram", ValueError, OSError)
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
