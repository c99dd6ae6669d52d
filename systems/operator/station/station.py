"""Everything the page's server thread and the diagram's thread share, behind one lock.

The server thread (server.py) calls ``connect`` / ``disconnect`` / ``heartbeat`` / ``click`` / ``stop`` /
``take_control`` / ``snapshot`` for each page; the diagram's thread (web_operator.py, called by the gate)
calls ``ask`` / ``answer`` / ``answered`` / ``observe``. Nothing else crosses between them, and every method
holds the lock only for a few dict operations, so neither thread ever waits on the other's work.

Rules a surgeon can rely on:
- one page controls: the first page to connect (with the token, where one is required); any other page is
  read-only, says so, and its clicks are refused with the reason. A page that reloads or reconnects keeps
  control (it is known by the page id it keeps in its tab); another page may take control only while the
  controlling page is not connected;
- a click answers only the question it was made on (``qid``): a click on an older question, a plan id that is
  not the plan under review, or a button that does not apply is refused with the reason; an accepted click is
  acknowledged at once and its result ("adjusted +5 mm") is shown once the gate has taken it;
- each click carries a page-made id: a click sent again after a reconnection gets its first answer back,
  never a second effect;
- STOP is taken from every page (read-only ones too, as any emergency stop), and needs no question;
- the controlling page's connection lost while the arm moves presses STOP ("connection lost"): the arm
  holds until a page answers what comes next.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

from lapclip.systems.operator.station.screen import (
    ACTION_NEEDS,
    ACTIONS,
    MAX_ADJUST_MM,
    clip_position,
    clip_rows,
    display_state,
)

_KEEP_ACKS = 256  # answers kept for clicks sent again after a reconnection


@dataclass
class Page:
    """One page (a browser tab, known by the id it keeps across reloads) and its connection."""

    page_id: str
    n: int
    address: str
    conn: int | None = None       # the live connection, None while disconnected
    last_seen: float = 0.0

    @property
    def name(self) -> str:
        return f"page:{self.n}@{self.address}"


@dataclass
class Question:
    """What the gate asks now: its id (a click names it), kind (screen.QUESTION_ACTIONS), text and buttons."""

    qid: int
    kind: str
    text: str
    actions: tuple[str, ...]
    plan_id: str = ""
    asked_wall: float = 0.0


@dataclass
class Click:
    """An accepted click, waiting for the gate to take it."""

    qid: int
    action: str
    by: str
    click_id: str
    plan_id: str = ""
    shift_mm: float = 0.0
    wall: float = field(default_factory=time.time)


class Station:
    """The shared state of the operator's station (see the module docstring).

    Args:
        order: the run's clips in order, ("vessel", index).
        limit_s: the run's limit (its simulation_duration), s; the page shows the time left before it.
        moving: returns True while the arm moves on an approved plan (default: from the observed gate mode).
    """

    def __init__(self, order, *, limit_s: float | None = None):
        self._lock = threading.RLock()
        self.order = [tuple(c) for c in order]
        self.limit_s = limit_s
        self.meshcat_url = ""
        self._pages: dict[str, Page] = {}
        self._conns: dict[int, str] = {}          # connection -> page id
        self._next_conn = 0
        self._control: str | None = None          # the controlling page's id
        self._question: Question | None = None
        self._qid = 0
        self._pending: Click | None = None
        self._last: dict | None = None            # the last click's result, as the page shows it
        self._acks: OrderedDict = OrderedDict()   # (page id, click id) -> ack
        self._gate = None                         # the last observed gate_core.GateState
        self._t = 0.0
        self._switch = None
        self._ended = ""
        self._qkey = None
        self.version = 0

    # ---- the STOP switch and the gate's state (diagram side) ------------------------------------------
    def attach_stop(self, switch) -> None:
        with self._lock:
            self._switch = switch
            self.version += 1

    def observe(self, state, t: float) -> None:
        with self._lock:
            if state is not self._gate or abs(t - self._t) >= 0.25:
                self.version += 1
            self._gate, self._t = state, float(t)

    def end(self, text: str) -> None:
        """The run is over (the page says so; clicks are refused from now on)."""
        with self._lock:
            self._ended = text
            self._question, self._pending = None, None
            self.version += 1

    # ---- questions (diagram side) -----------------------------------------------------------------------
    def ask(self, key, kind: str, text: str, actions, plan_id: str = "") -> int:
        """The gate's question now; a new ``key`` makes a new question id (earlier clicks answer nothing).
        Returns the question id."""
        with self._lock:
            q = self._question
            if q is not None and self._qkey == key:
                if q.text != text or q.actions != tuple(actions):
                    q.text, q.actions = text, tuple(actions)
                    self.version += 1
                return q.qid
            self._drop_pending()
            self._qid += 1
            self._qkey = key
            self._question = Question(self._qid, kind, text, tuple(actions), plan_id, time.time())
            self.version += 1
            return self._qid

    def clear_question(self) -> None:
        """The gate no longer asks (it went on: planning, moving, done, stopped)."""
        with self._lock:
            if self._question is not None:
                self._drop_pending()
                self._question, self._qkey = None, None
                self.version += 1

    def question_kind(self) -> str:
        with self._lock:
            return self._question.kind if self._question is not None else ""

    def _drop_pending(self) -> None:
        if self._pending is not None:  # accepted on a question the gate no longer asks
            self._last = self._result(self._pending.by, False, f"click ignored: the question changed "
                                      f"before '{self._pending.action}' was carried out")
            self._pending = None

    def answer(self, qid: int) -> Click | None:
        """The accepted click for question ``qid`` (taken: it is returned once, and the question is answered:
        off the page until the gate asks again), or None."""
        with self._lock:
            c = self._pending
            if c is None or c.qid != qid:
                return None
            self._pending = None
            self._question, self._qkey = None, None
            self.version += 1
            return c

    def answered(self, click: Click, text: str, ok: bool = True) -> None:
        """What the gate did with ``click`` ("adjusted +5 mm"): the page's "last click" line."""
        with self._lock:
            self._last = self._result(click.by, ok, text)
            self.version += 1

    def _result(self, by: str, ok: bool, text: str) -> dict:
        return {"text": text, "by": by, "ok": bool(ok), "wall": time.time(), "t": self._t}

    # ---- pages (server side) ------------------------------------------------------------------------------
    def connect(self, page_id: str, address: str) -> int:
        """A page's new connection; returns its connection id. The first page controls; the controlling
        page reconnecting gets control back."""
        with self._lock:
            page = self._pages.get(page_id)
            if page is None:
                page = self._pages[page_id] = Page(page_id, len(self._pages) + 1, address)
            self._next_conn += 1
            conn = self._next_conn
            self._conns[conn] = page_id
            if page.conn is None:  # (a second connection of the same page, a duplicated tab, stays read-only)
                page.conn, page.address = conn, address
            page.last_seen = time.monotonic()
            if self._control is None:
                self._control = page_id
            self.version += 1
            return conn

    def disconnect(self, conn: int, why: str = "connection lost") -> None:
        """A connection ended. The controlling page's, while the arm moves: STOP is pressed."""
        with self._lock:
            page_id = self._conns.pop(conn, None)
            page = self._pages.get(page_id)
            if page is None or page.conn != conn:
                return
            page.conn = None
            self.version += 1
            if page_id == self._control and self._switch is not None and self._moving() and not self._ended:
                self._switch.press(f"{page.name} ({why})")

    def heartbeat(self, conn: int) -> None:
        with self._lock:
            page = self._pages.get(self._conns.get(conn))
            if page is not None:
                page.last_seen = time.monotonic()

    def _page(self, conn: int) -> Page | None:
        page = self._pages.get(self._conns.get(conn))
        return page if page is not None and page.conn == conn else None

    def controls(self, conn: int) -> bool:
        with self._lock:
            page = self._page(conn)
            return page is not None and page.page_id == self._control

    def controller(self) -> Page | None:
        with self._lock:
            return self._pages.get(self._control)

    def _moving(self) -> bool:
        return getattr(self._gate, "mode", "") in ("execute", "retract")

    # ---- clicks (server side) -------------------------------------------------------------------------------
    def take_control(self, conn: int) -> dict:
        """A read-only page takes control: only while the controlling page is not connected."""
        with self._lock:
            page = self._page(conn)
            if page is None:
                return {"ok": False, "text": "take control refused: this connection is closed"}
            holder = self._pages.get(self._control)
            if holder is page:
                return {"ok": True, "text": f"{page.name} already controls"}
            if holder is not None and holder.conn is not None:
                return {"ok": False, "text": f"take control refused: {holder.name} is connected and controls"}
            self._control = page.page_id
            self._last = self._result(page.name, True, f"{page.name} took control"
                                      + (f" from {holder.name} (disconnected)" if holder else ""))
            self.version += 1
            return {"ok": True, "text": self._last["text"]}

    def stop(self, conn: int) -> dict:
        """STOP from any connected page: presses the switch with the page's name."""
        with self._lock:
            page = self._page(conn)
            if page is None:
                return {"ok": False, "text": "STOP not taken: this connection is closed"}
            if self._switch is None:
                return {"ok": False, "text": "STOP not taken: this run has no STOP switch (use the robot's "
                                             "emergency stop)"}
            self._switch.press(page.name)
            self._last = self._result(page.name, True, f"STOP pressed by {page.name}: the arm holds")
            self.version += 1
            return {"ok": True, "text": self._last["text"]}

    def click(self, conn: int, msg: dict) -> dict:
        """A page's click: acknowledged (``ok`` True: accepted, the gate takes it at its next step) or refused
        with the reason. The same click id again returns the first answer."""
        with self._lock:
            page = self._page(conn)
            click_id = str(msg.get("id", ""))
            key = (page.page_id if page else None, click_id)
            if click_id and key in self._acks:
                return self._acks[key]
            ack = self._click(page, msg, click_id)
            ack = {"type": "ack", "id": click_id, **ack}
            if click_id and page is not None:
                self._acks[key] = ack
                while len(self._acks) > _KEEP_ACKS:
                    self._acks.popitem(last=False)
            if not ack["ok"] and page is not None and page.page_id == self._control:
                self._last = self._result(page.name, False, ack["text"])  # (a read-only page's refusal: its own)
            self.version += 1
            return ack

    def _click(self, page: Page | None, msg: dict, click_id: str) -> dict:
        action = str(msg.get("action", ""))
        if page is None:
            return {"ok": False, "text": "click ignored: this connection is closed"}
        if action not in ACTIONS:
            return {"ok": False, "text": f"click ignored: unknown action '{action}'"}
        if page.page_id != self._control:
            holder = self._pages.get(self._control)
            return {"ok": False, "text": f"click ignored: this page is read-only ({holder.name} controls)"}
        if self._ended:
            return {"ok": False, "text": f"click ignored: the procedure has ended ({self._ended})"}
        q = self._question
        if q is None or action not in q.actions:
            return {"ok": False, "text": f"click ignored: {ACTION_NEEDS.get(action, 'not asked now')}"}
        try:
            qid = int(msg.get("qid", -1))
        except (TypeError, ValueError):
            qid = -1
        if qid != q.qid:
            return {"ok": False, "text": "click ignored: it was made on an earlier question (the screen has "
                                         "changed since)"}
        if self._pending is not None:
            return {"ok": False, "text": f"click ignored: the previous click ('{self._pending.action}') is still "
                                         "being carried out"}
        plan_id, shift_mm = "", 0.0
        if action == "approve_plan":
            plan_id = str(msg.get("plan_id", ""))
            if plan_id != q.plan_id:
                return {"ok": False, "text": f"click ignored: the plan on the screen ({plan_id or 'none'}) is not "
                                             f"the plan under review ({q.plan_id})"}
        if action == "adjust":
            try:
                shift_mm = float(msg.get("shift_mm"))
            except (TypeError, ValueError):
                shift_mm = float("nan")
            if not (abs(shift_mm) <= MAX_ADJUST_MM and shift_mm != 0.0):
                return {"ok": False, "text": f"click ignored: an adjustment is a non-zero number of mm up to "
                                             f"{MAX_ADJUST_MM:g}, got {msg.get('shift_mm')!r}"}
        self._pending = Click(q.qid, action, page.name, click_id, plan_id, shift_mm)
        return {"ok": True, "text": f"received: {action.replace('_', ' ')}"
                                    + (f" {shift_mm:+g} mm" if action == "adjust" else "")}

    # ---- what a page shows (server side) ---------------------------------------------------------------
    def snapshot(self, conn: int | None = None) -> dict:
        """The page's whole state: sent on connection and whenever it changes (a reconnecting page gets
        everything back)."""
        with self._lock:
            g = self._gate
            page = self._page(conn) if conn is not None else None
            holder = self._pages.get(self._control)
            stopped = bool(self._switch is not None and self._switch.pressed())
            key, word = display_state(getattr(g, "mode", None), getattr(g, "outcome", ""), stopped)
            if self._ended and getattr(g, "mode", "") != "done":
                key, word = "ended", "ended"
            clip = getattr(g, "clip", None)
            pos = clip_position(self.order, clip)
            q = self._question
            time_left = None if self.limit_s is None or g is None else max(0.0, self.limit_s - self._t)
            return {
                "type": "state",
                "state": key, "word": word,
                "reason": getattr(g, "reason", "") or "",
                "ended": self._ended,
                "clip": None if clip is None else {"vessel": clip[0], "index": int(clip[1]),
                                                   "n": pos[0] if pos else None, "of": len(self.order)},
                "clips": clip_rows(self.order, getattr(g, "records", ()), clip),
                "question": None if q is None else {"qid": q.qid, "kind": q.kind, "text": q.text,
                                                    "actions": list(q.actions), "plan_id": q.plan_id},
                "pending": None if self._pending is None else {"action": self._pending.action,
                                                               "by": self._pending.by},
                "last_click": self._last,
                "limit_s": self.limit_s,  # (no sim time here: a page is sent a state only when what it shows changes)
                "time_left_s": None if time_left is None else round(time_left),
                "stop": {"available": self._switch is not None, "pressed": stopped,
                         "by": self._switch.pressed_by() if stopped else ""},
                "me": page.name if page else "", "role": "control" if page and holder is page else "read-only",
                "controller": holder.name if holder else "",
                "controller_connected": bool(holder and holder.conn is not None),
                "meshcat_url": self.meshcat_url,
            }
