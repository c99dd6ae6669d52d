"""The gate's planner, run outside the diagram's update events (docs/architecture.md, "The diagram").

Planning a clip motion takes from a fraction of a second to seconds; done inside the gate's update event it
would stall the whole diagram (on the real arm: the 1 kHz command stream) that long. So the gate's core
(gate_core.py) only makes a :class:`~lapclip.systems.operator.gate_core.PlanRequest`, and
:class:`PlanningWorker` runs the planner on it in one daemon worker thread of its own (results as
``concurrent.futures.Future``; requests planned one at a time in the order made, as the planner's own state
expects). The gate
collects the :class:`~lapclip.systems.operator.gate_core.PlanResult` at a later update, in one of two ways:

- ``wait=True`` (simulation, the default): at the first update after the request, waiting there for the
  result if it is not ready yet. The result thus enters the diagram at a fixed simulation time whatever
  the planning took in wall time, so a simulated run is deterministic (same plans, same times);
- ``wait=False`` (the real arm, wall-clock rate): each update only polls; until the result is there the
  gate holds (no plan reaches the controller) and the rest of the diagram runs on.

The planner shares the interpreter's lock with the diagram: while it plans, the diagram's Python steps wait
their turn (Python's switch interval, 5 ms, or the planner's longest single call into compiled code), so on
the real arm a step lags by milliseconds, never by the whole planning; the gate only plans while the arm
holds at rest (a target approved, a clip closed).

A planner exception becomes the result's ``error`` (the gate then ends with a fault naming it). Results
are keyed by the request object itself: a request found in a gate state but never submitted (a copied or
restored Context) is submitted when first asked for.
"""

from __future__ import annotations

import queue
import threading
import weakref
from concurrent.futures import Future

from lapclip.systems.operator.gate_core import PlanRequest, PlanResult


def run_request(planner, scene_query, request: PlanRequest) -> PlanResult:
    """Plans one request with ``planner`` (``plan_clip(q, X_WT, scene_query, vessel=, index=)`` and
    ``plan_retract(q, scene_query, vessel=, index=)``, e.g. lapclip.systems.rcm.planner.ClipPlanner).
    A ``scene_query`` with ``for_request`` (systems/rcm/cloud_clearance.py) gives the query of this
    request's capture."""
    try:
        if hasattr(scene_query, "for_request"):
            scene_query = scene_query.for_request(request)
        if request.kind == "clip":
            plan = planner.plan_clip(request.q, request.X_WT, scene_query, vessel=request.vessel,
                                     index=request.index)
        elif request.kind == "retract":
            plan = planner.plan_retract(request.q, scene_query, vessel=request.vessel, index=request.index)
        else:
            raise ValueError(f"unknown plan request kind '{request.kind}'")
    except Exception as e:
        return PlanResult(request.request_id, error=f"{type(e).__name__}: {e}")
    return PlanResult(request.request_id, plan=plan)


def _serve(requests: queue.SimpleQueue) -> None:
    """The worker thread: runs (future, function, args) items in order until it gets None."""
    while True:
        item = requests.get()
        if item is None:
            return
        future, function, args = item
        if not future.set_running_or_notify_cancel():
            continue
        try:
            future.set_result(function(*args))
        except BaseException as e:  # (run_request catches the planner's own errors)
            future.set_exception(e)


class PlanningWorker:
    """Runs plan requests in one worker thread (see the module docstring).

    The thread is a daemon of its own, not a ``concurrent.futures`` pool's: a Ctrl-C that lands while a pool
    starts its thread leaves that thread unregistered, and the interpreter then waits for it forever at
    exit. A daemon thread never keeps the process alive.

    Args:
        planner: the planner object (run_request).
        scene_query: passed to the planner: the shaft clearance (per request from its capture, or a fixed
            q -> m callable), or None.
        keep: how many recent requests' results are kept.
    """

    def __init__(self, planner, scene_query=None, *, keep: int = 4):
        self.planner = planner
        self.scene_query = scene_query
        self._keep = keep
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=_serve, args=(self._requests,), name="lapclip-planner",
                                        daemon=True)
        self._thread.start()
        self._futures: dict[int, tuple[PlanRequest, Future]] = {}
        weakref.finalize(self, self._requests.put, None)

    def submit(self, request: PlanRequest) -> None:
        """Start planning ``request`` (once: a request already submitted is not planned again)."""
        entry = self._futures.get(id(request))
        if entry is not None and entry[0] is request:
            return
        future: Future = Future()
        self._futures[id(request)] = (request, future)
        self._requests.put((future, run_request, (self.planner, self.scene_query, request)))
        while len(self._futures) > self._keep:
            self._futures.pop(next(iter(self._futures)))

    def result(self, request: PlanRequest, *, wait: bool) -> PlanResult | None:
        """The result of ``request``: waits for it (``wait``) or returns None while it is not ready."""
        self.submit(request)
        future = self._futures[id(request)][1]
        if not wait and not future.done():
            return None
        return future.result()

    def close(self) -> None:
        """Stops the worker thread once the running request is done (queued ones are dropped)."""
        for _, future in self._futures.values():
            future.cancel()
        self._requests.put(None)
