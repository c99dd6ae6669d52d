"""Prints the commands around a reflex from serve.py's trace (LAPCLIP_FRANKA_SIM_TRACE=FILE).

``python tests/franka_sim/trace_view.py FILE [JOINT_INDEX] [COUNT]``: one line per received ("rx") or
extrapolated ("ex") command, with the client's own per-cycle velocity and acceleration on that joint
(differences of the received commands only, so an extrapolated guess does not enter them).
"""

import json
import sys


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 1
    events = json.loads(open(argv[0]).read())
    joint = int(argv[1]) if len(argv) > 1 else 3
    count = int(argv[2]) if len(argv) > 2 else 40
    events = events[-count:]
    t0 = events[0]["t"]
    sent = []     # the client's stream: received commands only
    for e in events:
        q = e["q_c"][joint] if e.get("q_c") else float("nan")
        line = f"{(e['t'] - t0) * 1e3:8.2f} ms  {e['kind']}  id {e['id']}  q {q:+.7f}"
        if e["kind"] == "rx":
            sent.append(q)
            if len(sent) > 1:
                line += f"  v {(sent[-1] - sent[-2]) * 1e3:+8.4f} rad/s"
            if len(sent) > 2:
                line += f"  a {(sent[-1] - 2 * sent[-2] + sent[-3]) * 1e6:+8.2f} rad/s^2"
            if not e.get("fresh", True):
                line += "  (late)"
            if e.get("violation"):
                line += f"  <- {e['violation']}"
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
