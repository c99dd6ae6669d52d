"""How many torch threads an inference gets: as many as there are CPUs nobody else is using, up to a cap.

torch's intra-op threads meet at a barrier after every operator, so one thread that shares its CPU with a
busy process holds up all the others for whole scheduler slices: beside two busy processes on the 2-core
machine, one 2-thread segmentation took 3-8 s instead of 0.11 s. A thread per *free* CPU keeps the threads on
CPUs of their own, so a busy neighbour costs perception only the CPUs it takes.

``free_cpus()`` reads the CPUs this process may run on (``os.sched_getaffinity``) and the number of runnable
tasks on the machine right now (the kernel's instantaneous count, the 4th field of /proc/loadavg) less this
process's own runnable threads (/proc/self/task: torch's workers spin for a while after each operator), the
smallest of a few samples (a busy neighbour is runnable in every one). Where /proc is missing (not Linux),
every CPU of the affinity mask counts as free.

Measured (2 cores, one 4,650-point view, one busy process beside it): 2 threads whatever the load 908 ms
p50, 2,173 ms p90 (alone 35 ms); the policy's 1 thread 114 ms. OMP_WAIT_POLICY=PASSIVE (threads sleep at
each barrier) bounded the 2-thread case (134 ms) but doubled the time alone (68 ms), so torch's default wait
stays.
"""

from __future__ import annotations

import os
import time

LOADAVG = "/proc/loadavg"


def usable_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def runnable_own(tasks: str = "/proc/self/task") -> int:
    """This process's threads that are runnable now (the calling thread among them; 1 when unknown)."""
    n = 0
    try:
        for tid in os.listdir(tasks):
            try:
                with open(f"{tasks}/{tid}/stat") as f:
                    n += f.read().rsplit(")", 1)[1].split()[0] == "R"
            except (OSError, IndexError):
                continue  # a thread that ended meanwhile
    except OSError:
        return 1
    return max(1, n)


def runnable_others(path: str = LOADAVG, tasks: str = "/proc/self/task") -> int | None:
    """Runnable tasks of other processes on the machine now (None when unknown). This process's own threads
    do not count: torch's workers still spinning after the last operator are no neighbour."""
    try:
        with open(path) as f:
            field = f.read().split()[3]
        return max(0, int(field.split("/")[0]) - runnable_own(tasks))
    except (OSError, IndexError, ValueError):
        return None


def free_cpus(samples: int = 3, interval_s: float = 0.0005, path: str = LOADAVG,
              tasks: str = "/proc/self/task") -> int:
    """Usable CPUs not taken by other processes' runnable tasks (at least 1): the best of ``samples`` readings."""
    n = usable_cpus()
    busy = None
    for i in range(max(1, samples)):
        b = runnable_others(path, tasks)
        if b is None:
            return n
        busy = b if busy is None else min(busy, b)
        if busy == 0:
            break
        if i + 1 < samples:
            time.sleep(interval_s)
    return max(1, n - min(busy, n))


def inference_threads(max_threads: int, adapt: bool = True) -> int:
    """Threads for the next inference: ``max_threads``, capped by free_cpus() when ``adapt``; max_threads <= 0:
    torch's current count (not adapted)."""
    import torch

    if max_threads <= 0:
        return torch.get_num_threads()
    return max(1, min(max_threads, free_cpus())) if adapt else max_threads


def set_inference_threads(max_threads: int, adapt: bool = True) -> int:
    """Set torch's intra-op threads to inference_threads(...) when they differ; returns the count."""
    import torch

    n = inference_threads(max_threads, adapt)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n
