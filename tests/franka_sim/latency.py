"""How late a SCHED_FIFO thread wakes on this machine: a 1 kHz sleep loop per CPU (cyclictest's idea).

    python tests/franka_sim/latency.py [SECONDS (default 30)]

Needs root (or CAP_SYS_NICE) for SCHED_FIFO. A control loop (franka-rs's, franka-sim's) can be no more
punctual than this: on the 2-core VM of this project an otherwise idle machine showed wake-ups up to
5-8 ms late a few times in 30 s, above every priority in the guest (the host descheduling a virtual CPU),
which is what the e2e runs' bursts of 5-6 lost command cycles look like.
"""

import os
import sys
import time
from multiprocessing import Process, Queue


def probe(cpu: int, seconds: float, out: Queue) -> None:
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))
    late = []
    t_end = time.monotonic() + seconds
    nxt = time.monotonic()
    while time.monotonic() < t_end:
        nxt += 1e-3
        d = nxt - time.monotonic()
        if d > 0:
            time.sleep(d)
        late.append(time.monotonic() - nxt)
    late.sort()
    n = len(late)
    out.put((cpu, n, 1e3 * late[n // 2], 1e3 * late[int(n * 0.999)], 1e3 * late[-1],
             sum(x > 2e-3 for x in late), sum(x > 4e-3 for x in late)))


def main() -> int:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 30.0
    q: Queue = Queue()
    procs = [Process(target=probe, args=(c, seconds, q)) for c in sorted(os.sched_getaffinity(0))]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    while not q.empty():
        cpu, n, p50, p999, worst, over2, over4 = q.get()
        print(f"cpu {cpu}: {n} wake-ups, late p50 {p50:.3f} ms, p99.9 {p999:.3f} ms, max {worst:.2f} ms; "
              f"> 2 ms: {over2}, > 4 ms: {over4}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
