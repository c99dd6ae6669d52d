"""``lapclip driver franka --robot-ip IP [--lcm-url URL] [--key-file KEY] [--model panda|fr3]``: the robot side.

drake-franka-driver's LCM contract (PANDA_COMMAND in, PANDA_STATUS out, position mode: the ``LcmContract``
of systems/hardware/contract.py, which the diagram's hardware station keeps too) over franka-rs; the loop is
systems/hardware/franka_driver.py, the per-message logic systems/hardware/franka_commands.py. Runs until
Ctrl-C / SIGTERM (the arm then holds the last accepted command), ``--duration-s``, or a robot fault (exit 2,
the reason in one line). ``--stats-json`` writes what the loop measured (loop rate, gaps, tracking, command
counts, refusals).

It prints the bus it listens on and who can reach it. ``--key-file``: the key the workstation's scenario
names too (``hardware.contract.key_file``); then only commands with a valid tag move the arm. Required
when the bus can leave this host (udpm ttl > 0): without it such a bus is refused. On a host-only bus
without a key it warns that any local process can command the arm. What it refuses:
docs/guide.md, "The real arm in detail".
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from lapclip.diagrams.cli.errors import UserError, report, user_errors
from lapclip.diagrams.cli.exitcodes import EXIT_NOT_COMPLETED, EXIT_OK
from lapclip.systems.hardware.contract import ROBOT_MODELS

# DriverConfig's fields (as its validate() names them) and the flags that set them.
FLAGS = {"fraction": "--fraction", "status_hz": "--status-hz", "playback_delay_s": "--playback-delay-s",
         "contract.command_expiry_s": "--expire-sec", "contract.status_channel": "--status-channel",
         "contract.command_channel": "--command-channel", "contract.model": "--model",
         "contract.command_period_s": "--expire-sec", "lcm_url": "--lcm-url", "max_jump_rad": "--max-jump-rad"}


def add_driver_arguments(parser: argparse.ArgumentParser) -> None:
    from lapclip.systems.hardware.franka_driver import DriverConfig

    d = DriverConfig()
    c = d.contract
    parser.add_argument("robot", choices=["franka"], help="the robot kind (franka: Panda or FR3 through franka-rs)")
    parser.add_argument("--robot-ip", required=True, help="the control box's address (franka-sim: 127.0.0.1)")
    parser.add_argument("--lcm-url", default=d.lcm_url, help=f"LCM URL (default {d.lcm_url})")
    parser.add_argument("--key-file", default="",
                        help="the shared key (the scenario's hardware.contract.key_file): only commands tagged "
                             "with it are obeyed; required when the bus can leave this host (ttl > 0)")
    parser.add_argument("--max-jump-rad", type=float, default=d.max_jump_rad,
                        help="refuse a command farther than this from the measured position, any joint "
                             f"(default {d.max_jump_rad:g} rad)")
    parser.add_argument("--model", choices=list(ROBOT_MODELS), default=c.model,
                        help=f"which joint range commands are checked against (default {c.model})")
    parser.add_argument("--expire-sec", type=float, default=c.command_expiry_s,
                        help="drop commands whose utime is further than this from the wall clock "
                             f"(default {c.command_expiry_s:g})")
    parser.add_argument("--status-channel", default=c.status_channel,
                        help=f"the channel PANDA_STATUS goes out on (default {c.status_channel})")
    parser.add_argument("--command-channel", default=c.command_channel,
                        help=f"the channel commands come in on (default {c.command_channel})")
    parser.add_argument("--fraction", type=float, default=d.fraction,
                        help="fraction of the robot's velocity/acceleration/jerk limits for shaping "
                             f"(default {d.fraction})")
    parser.add_argument("--status-hz", type=float, default=d.status_hz, help="PANDA_STATUS rate (default 1000)")
    parser.add_argument("--backend", choices=["robot", "impedance"], default=d.backend,
                        help="who tracks the shaped target: the robot's joint controller (default) or franka-rs's "
                             "impedance law")
    parser.add_argument("--feed", choices=["playback", "direct"], default=d.feed,
                        help="how commands reach franka-rs: replayed as a 1 kHz ramp a fixed delay behind the newest "
                             "(playback, default) or each one a new target (direct)")
    parser.add_argument("--playback-delay-s", type=float, default=d.playback_delay_s,
                        help=f"with --feed playback: how far playback runs behind the newest command (default "
                             f"{d.playback_delay_s})")
    parser.add_argument("--realtime", choices=["enforce", "ignore"], default=None,
                        help="libfranka's real-time check (default: FRANKA_REALTIME, else enforce; franka-sim: ignore)")
    parser.add_argument("--rt-priority", type=int, default=None,
                        help="SCHED_FIFO priority of the 1 kHz thread (default: franka-rs's)")
    parser.add_argument("--duration-s", type=float, default=None, help="stop after this long (default: run until "
                        "Ctrl-C / SIGTERM)")
    parser.add_argument("--stats-json", type=Path, default=None, help="write the loop's measured figures here")


@user_errors("driver")
def run_driver(args) -> int:
    from pydrake.lcm import DrakeLcm, DrakeLcmParams

    from lapclip.systems.hardware.command_auth import key_or_refusal
    from lapclip.systems.hardware.contract import LcmContract
    from lapclip.systems.hardware.franka_driver import (
        DriverConfig,
        DriverError,
        DriverFault,
        FrankaDriver,
        import_franka,
    )

    contract = LcmContract(status_channel=args.status_channel, command_channel=args.command_channel,
                           model=args.model, command_expiry_s=args.expire_sec, key_file=args.key_file)
    cfg = DriverConfig(robot_ip=args.robot_ip, lcm_url=args.lcm_url, contract=contract, fraction=args.fraction,
                       status_hz=args.status_hz, backend=args.backend, feed=args.feed,
                       playback_delay_s=args.playback_delay_s, realtime=args.realtime or "",
                       realtime_priority=args.rt_priority, max_jump_rad=args.max_jump_rad)
    try:
        cfg.validate()
    except ValueError as e:   # the config's field named first: say which flag sets it
        field, _, rest = str(e).partition(" ")
        raise UserError(f"{FLAGS.get(field, field)} {rest}") from None
    if args.duration_s is not None and not args.duration_s > 0:
        raise UserError(f"--duration-s must be a positive number of seconds, got {args.duration_s}")
    try:   # the bus's reach and the key: refused before the bus is even opened
        key_or_refusal(cfg.lcm_url, cfg.contract.key_file, "--key-file")
    except ValueError as e:
        raise UserError(str(e)) from None
    try:
        import_franka()
    except DriverError as e:  # the optional extra is missing
        raise UserError(str(e)) from None
    try:
        driver = FrankaDriver(cfg, DrakeLcm(DrakeLcmParams(lcm_url=cfg.lcm_url)))
    except DriverError as e:
        raise UserError(str(e)) from None
    except RuntimeError as e:   # DrakeLcm could not open the URL
        raise UserError(f"--lcm-url {cfg.lcm_url}: {str(e).strip().splitlines()[0]}") from None
    previous = signal.signal(signal.SIGTERM, lambda *_: driver.stop())
    signal.signal(signal.SIGINT, lambda *_: driver.stop())
    print(f"lapclip driver: {args.model} at {args.robot_ip}, LCM {cfg.lcm_url}, status at {cfg.status_hz:g} Hz; "
          "Ctrl-C to stop (the arm holds)", file=sys.stderr, flush=True)
    print(f"lapclip driver: {driver.announce()}", file=sys.stderr, flush=True)
    code = EXIT_OK
    try:
        driver.run(args.duration_s)
    except DriverError as e:
        code = report("driver", e)
    except DriverFault as e:
        print(f"lapclip driver: fault: {e}", file=sys.stderr)
        code = EXIT_NOT_COMPLETED
    finally:
        signal.signal(signal.SIGTERM, previous)
    stats = driver.stats.as_dict()
    print("lapclip driver: " + json.dumps(stats), file=sys.stderr)
    if args.stats_json:
        args.stats_json.write_text(json.dumps(stats, indent=1))
    return code
