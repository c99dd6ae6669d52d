"""``lapclip run --scenario Hardware [--operator terminal|page|meshcat|scripted] [--listen IF] [--out DIR]``: the arm.

The same diagram as ``simulate`` with the hardware station (drake-franka-driver's LCM contract,
diagrams/hardware.py), run in wall-clock time (the scenario's ``simulator_config``, Drake's SimulatorConfig:
target_realtime_rate 1, which a hardware scenario must say) on the scenario's LCM bus
(``lcm_buses[hardware.lcm_bus]``, Drake's DrakeLcmParams). Before anything else it waits
for a fresh PANDA_STATUS (``--wait-status-s``, default 5 s; none: exit 1, nothing was sent). The first
command equals the measured position (the hardware station's CommandGuard); every command is checked
against the Panda's limits before it leaves. The run ends when the operator is done or aborts, on
Ctrl-C or SIGTERM, or at ``simulation_duration``; the driver then holds the last command (position
mode), so the arm holds. Writes report.json and log.mcap as ``simulate`` does; same exit codes.

The operator defaults to the terminal: on the real arm every target and every plan is approved by a
person. ``--operator page`` serves the operator's page (on this machine only; ``--listen IFACE_OR_ADDRESS``
opens it on that interface, with a token), whose STOP is a software stop beside the robot's own emergency
stop. ``--operator scripted`` (approves by itself) is for runs against a robot simulator only.

``--with-driver franka --robot-ip IP`` runs the robot-side driver (``lapclip driver franka``) in this
process, on the same DrakeLcm (use ``hardware: {lcm_bus: default}``, memq://, and no LCM traffic leaves the
process): the one-PC set-up, and how the tests run the whole diagram against franka-sim.
``--driver-start-home`` (robot simulators only) first moves the arm to ``robot.q_home``, the
instrument in the trocar; on the real bench a person guides it there. The in-process driver keeps the
scenario's ``hardware.contract`` (``LcmContract``: channels, model, command expiry and period; ``--driver-model``
overrides its model). The driver's measured figures (loop rate, command counts, tracking) are written to
OUT/driver.json.
"""

from __future__ import annotations

import argparse
import time

from lapclip.diagrams.cli.errors import UserError, user_errors
from lapclip.diagrams.cli.exitcodes import EXIT_NOT_COMPLETED, procedure_exit_code


class NoRobotStatus(RuntimeError):
    """No PANDA_STATUS arrived in time (the driver is not running, or another LCM URL/channel)."""


def wait_for_status(lcm, channel: str, timeout_s: float, before_handle=None) -> float:
    """Blocks until one message arrives on ``channel`` of ``lcm``; returns the wait in seconds.
    ``before_handle``: called before each handling (an in-process driver's ``flush``).

    Raises:
        NoRobotStatus: none within timeout_s.
    """
    got = []
    # (pydrake's DrakeLcm cannot unsubscribe; the handler only records the first arrival.)
    lcm.Subscribe(channel, lambda data: got.append(time.monotonic()) if not got else None)
    t0 = time.monotonic()
    from lapclip.diagrams.cli.signals import INTERRUPTS

    while not got and time.monotonic() - t0 < timeout_s and not INTERRUPTS.pending():
        if before_handle is not None:
            before_handle()
        lcm.HandleSubscriptions(10 if before_handle is not None else 50)
    if not got:
        raise NoRobotStatus(f"no {channel} within {timeout_s:g} s on {lcm.get_lcm_url()}: is the robot-side "
                            "driver running (lapclip driver franka / drake-franka-driver)?")
    return got[0] - t0


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    from lapclip.diagrams.cli.simulate import add_common_scenario_arguments, add_listen_argument

    add_common_scenario_arguments(parser, default="Hardware")
    parser.add_argument("--operator", choices=("terminal", "page", "meshcat", "scripted"), default="terminal",
                        help="who approves every target and plan (default terminal; page: the operator's page; "
                             "scripted: robot simulators only)")
    add_listen_argument(parser)
    parser.add_argument("--out", default="out/run", help="output directory (default out/run); must be empty "
                        "unless --overwrite")
    parser.add_argument("--overwrite", action="store_true", help="replace the run already in --out")
    parser.add_argument("--wait-status-s", type=float, default=5.0,
                        help="how long to wait for the first PANDA_STATUS (default 5 s)")
    parser.add_argument("--with-driver", choices=["franka"], default=None,
                        help="run the robot-side driver in this process (one PC; memq:// LCM)")
    parser.add_argument("--robot-ip", default=None, help="with --with-driver: the control box's address")
    parser.add_argument("--driver-model", choices=["panda", "fr3"], default=None,
                        help="with --with-driver: the joint range it checks (default: the scenario's "
                             "hardware.contract.model; franka-sim: fr3)")
    parser.add_argument("--driver-rt-priority", type=int, default=None,
                        help="with --with-driver: SCHED_FIFO priority of its 1 kHz thread (default: franka-rs's)")
    parser.add_argument("--driver-start-home", action="store_true",
                        help="with --with-driver, robot simulators only: move to robot.q_home first")


@user_errors("run", ValueError, OSError)
def run_run(args) -> int:
    import math

    from pydrake.lcm import DrakeLcm

    from lapclip.diagrams.cli.outputs import OutputPlan
    from lapclip.diagrams.cli.signals import INTERRUPTS
    from lapclip.diagrams.cli.simulate import (
        apply_listen,
        check_run_inputs,
        run_files,
        run_inputs,
        scenario_from_args,
        start_page,
        write_interrupted,
    )
    from lapclip.systems.hardware.command_auth import bus_reach, describe_bus, key_or_refusal

    if not (math.isfinite(args.wait_status_s) and args.wait_status_s > 0):
        raise UserError(f"--wait-status-s must be a positive number of seconds, got {args.wait_status_s}")
    scenario = scenario_from_args(args)
    if scenario.station != "hardware":
        raise UserError(f"scenario '{args.scenario}' is simulated (station: {scenario.station}): use "
                        "`lapclip simulate`, or a scenario with station: hardware")
    scenario.operator.kind = args.operator
    apply_listen(args, scenario)
    if args.with_driver and not args.robot_ip:
        raise UserError("--with-driver needs --robot-ip")
    if (args.robot_ip or args.driver_start_home) and not args.with_driver:
        raise UserError("--robot-ip / --driver-start-home only go with --with-driver (else start `lapclip driver`)")
    check_run_inputs(scenario)
    plan = OutputPlan(args.out, run_files(scenario, hardware=True), command="run", overwrite=args.overwrite,
                      inputs=run_inputs(scenario)).check()
    # With the driver in this process the bus is memq://: no LCM traffic leaves the process, whatever bus
    # the scenario names for a driver on another PC.
    url = "memq://" if args.with_driver else scenario.lcm_buses[scenario.hardware.lcm_bus].lcm_url
    try:
        bus_reach(url)
    except ValueError as e:
        raise UserError(f"lcm_buses.{scenario.hardware.lcm_bus}.lcm_url {e}") from None
    try:   # a bus that can leave the host needs the key: refused before the bus is opened
        key_or_refusal(url, scenario.hardware.contract.key_file, "hardware.contract.key_file")
    except ValueError as e:
        raise UserError(str(e)) from None
    lcm = DrakeLcm(url)
    print(f"LCM {describe_bus(url)}", flush=True)
    status_channel = scenario.hardware.contract.status_channel
    driver = thread = page = None
    out = None
    wall0 = time.monotonic()
    report = None
    try:
        if args.with_driver:
            driver, thread = _start_driver(args, scenario, lcm)
        try:
            waited = wait_for_status(lcm, status_channel, args.wait_status_s,
                                     before_handle=None if driver is None else driver.flush)
        except NoRobotStatus as e:
            if not INTERRUPTS.pending():
                raise UserError(str(e)) from None
            waited = None
        if waited is None and not plan.removes_nothing:
            # Interrupted before the robot answered: the earlier run in --out stays (the new one never began).
            print(f"lapclip run: interrupted before the robot's status came; {plan.out} left as it was", flush=True)
            return EXIT_NOT_COMPLETED
        out = plan.commit()    # the run is validated (and the robot answered): the earlier run may go now
        INTERRUPTS.arm()
        print(f"robot status on {status_channel} after {waited:.2f} s; running at wall-clock rate", flush=True)
        # At the scenario's simulator_config (LoadScenario holds a hardware scenario to target_realtime_rate 1).
        from lapclip.diagrams.procedure import RunProcedure

        page, meshcat = start_page(scenario)
        report = RunProcedure(scenario, out_dir=out, hardware=True, lcm=lcm, operator=page, meshcat=meshcat,
                              interrupted=INTERRUPTS.pending)
    except KeyboardInterrupt:
        if out is None and plan.removes_nothing:
            out = plan.commit()
        if out is not None:
            write_interrupted(out, scenario, wall_s=time.monotonic() - wall0, hardware=True)
        print("lapclip run: interrupted" + (" (report.json: interrupted)" if out is not None else ""), flush=True)
        return EXIT_NOT_COMPLETED
    finally:
        if page is not None:
            page.close(report["status"] if report else "interrupted")
        fault = _stop_driver(driver, thread, out)
    if fault:
        print(f"lapclip run: the driver faulted: {fault}", flush=True)
        return procedure_exit_code("fault", report["closed_count"], report["clip_count"])
    # No ground truth on the real bench: a clip counts as done when it was closed (the operator judges it).
    return procedure_exit_code(report["status"], report["closed_count"], report["clip_count"])


def _start_driver(args, scenario, lcm):
    """The robot-side driver in this process, on ``lcm`` and the scenario's own LcmContract."""
    import dataclasses

    from lapclip.diagrams.cli.signals import INTERRUPTS
    from lapclip.systems.hardware.franka_driver import DriverConfig, FrankaDriver, run_in_thread

    hw = scenario.hardware
    contract = hw.contract if args.driver_model is None else dataclasses.replace(hw.contract, model=args.driver_model)
    cfg = DriverConfig(robot_ip=args.robot_ip, lcm_url=lcm.get_lcm_url(), contract=contract,
                       start_at=tuple(float(v) for v in scenario.robot.q_home) if args.driver_start_home else None,
                       realtime_priority=args.driver_rt_priority)
    driver = FrankaDriver(cfg, lcm, pump=False)   # the diagram's LcmInterfaceSystem pumps this DrakeLcm
    print(f"driver: {driver.announce()}", flush=True)
    try:
        thread = run_in_thread(driver, timeout_s=cfg.start_timeout_s + 10, give_up=INTERRUPTS.pending)
    except BaseException:   # a signal or a failed start: the driver's thread is told to stop
        driver.stop()
        raise
    print(f"driver: connected to {args.robot_ip} ({contract.model})", flush=True)
    return driver, thread


def _stop_driver(driver, thread, out) -> str:
    """Stops the in-process driver (the arm holds its last target); writes OUT/driver.json. Returns the
    driver's fault ('' when none)."""
    if driver is None:
        return ""
    import json

    driver.stop()
    thread.join(15)
    fault = "" if thread.error is None else str(thread.error)
    stats = {**driver.stats.as_dict(), "fault": fault}
    if out is not None:
        (out / "driver.json").write_text(json.dumps(stats, indent=1))
    print("driver: " + json.dumps(stats), flush=True)
    return fault
