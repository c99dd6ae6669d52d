"""The operator's page without a browser: the screen's words, the shared station, the WebOperator the gate
asks, and the Starlette app's WebSocket protocol through Starlette's TestClient (state on connection, clicks
acknowledged or refused with the reason, one controlling page, the token when opted in, reconnection)."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import pytest

from lapclip.systems.operator.config import OperatorConfig
from lapclip.systems.operator.station.screen import clip_rows, display_state, plan_text
from lapclip.systems.operator.station.station import Station
from lapclip.systems.operator.stop import StopSwitch
from lapclip.systems.types import ClipRecord, ClipTarget, Plan

ORDER = [("cystic_duct", 0), ("cystic_duct", 1)]
PAGE_A, PAGE_B = "pageaaaa1", "pagebbbb2"


def _target(found=True, p=(0.6, 0.01, 0.04)):
    return ClipTarget(vessel="cystic_duct", index=0, fraction=0.35, p_W=np.array(p if found else [np.nan] * 3),
                      found=found)


def _plan(plan_id="clip-1", ok=True):
    return Plan(plan_id=plan_id, vessel="cystic_duct", index=0, X_WT_target=None, t_s=np.zeros(2),
                q=np.zeros((2, 7)), p_WT=np.zeros((2, 3)), R_WT=np.tile(np.eye(3), (2, 1, 1)),
                phase=np.array(["approach", "insert"], dtype=object), t_insert_end_s=1.0, duration_s=2.5, ok=ok,
                reason="" if ok else "clearance -1.0 mm", verification={"max_rcm_error_m": 1e-4})


# ---- the screen's words --------------------------------------------------------------------------------------

def test_display_state_names_every_mode_in_the_words_of_the_screen():
    assert display_state("wait_localization") == ("waiting", "waiting for capture")
    assert display_state("review_target")[1] == "target review"
    assert display_state("planning_retract")[1] == "planning"
    assert display_state("retract_review")[1] == "plan review"
    assert display_state("execute")[1] == "MOVING" and display_state("retract")[1] == "MOVING"
    assert display_state("close")[1] == "at target"
    assert display_state("done", "completed")[1] == "done"
    assert display_state("done", "aborted")[1] == "aborted"
    assert display_state("done", "fault")[1] == "fault"
    assert display_state("stopped")[1] == "STOPPED"
    # A pressed switch shows STOPPED at once, before the gate's next step; an ended run still says how it ended.
    assert display_state("execute", stopped=True)[1] == "STOPPED"
    assert display_state("done", "aborted", stopped=True)[1] == "aborted"


def test_clip_rows_give_each_clip_its_result():
    records = (ClipRecord("cystic_duct", 0, status="closed"), ClipRecord("cystic_duct", 1))
    rows = clip_rows(ORDER + [("cystic_artery", 0)], records, current=("cystic_duct", 1))
    assert [r["result"] for r in rows] == ["closed", "in progress", "to do"]
    assert [r["name"] for r in rows] == ["duct 0", "duct 1", "artery 0"] and rows[1]["current"]
    assert "FAILED verification: clearance -1.0 mm" in plan_text(_plan(ok=False))


# ---- the station: one controlling page, clicks answered or refused -----------------------------------------------

def test_first_page_controls_the_second_is_read_only_and_its_clicks_are_refused():
    st = Station(ORDER)
    a, b = st.connect(PAGE_A, "127.0.0.1"), st.connect(PAGE_B, "127.0.0.1")
    qid = st.ask("k", "plan", "plan", ("approve_plan", "abort"), plan_id="clip-1")
    refused = st.click(b, {"id": "b1", "action": "approve_plan", "qid": qid, "plan_id": "clip-1"})
    assert not refused["ok"] and "read-only" in refused["text"] and "page:1@127.0.0.1 controls" in refused["text"]
    assert st.answer(qid) is None
    assert st.snapshot(b)["role"] == "read-only" and st.snapshot(a)["role"] == "control"
    ok = st.click(a, {"id": "a1", "action": "approve_plan", "qid": qid, "plan_id": "clip-1"})
    assert ok["ok"], ok
    click = st.answer(qid)
    assert click.by == "page:1@127.0.0.1" and click.plan_id == "clip-1"
    assert st.answer(qid) is None  # taken once


@pytest.mark.parametrize("msg, why", [
    ({"action": "approve_plan", "plan_id": "clip-1"}, "no plan under review"),
    ({"action": "close"}, "the jaws are not at a target"),
    ({"action": "adjust", "shift_mm": 50}, "up to 10"),
    ({"action": "launch"}, "unknown action"),
])
def test_a_click_that_does_not_apply_is_refused_with_the_reason(msg, why):
    st = Station(ORDER)
    a = st.connect(PAGE_A, "127.0.0.1")
    qid = st.ask("t", "target", "target", ("approve_target", "adjust", "abort"))
    ack = st.click(a, {"id": "x", "qid": qid, **msg})
    assert not ack["ok"] and why in ack["text"], ack
    assert st.snapshot(a)["last_click"]["text"] == ack["text"]  # the controller's refusal is its last click


def test_a_click_on_an_earlier_question_or_another_plan_answers_nothing():
    st = Station(ORDER)
    a = st.connect(PAGE_A, "127.0.0.1")
    q1 = st.ask("p1", "plan", "plan 1", ("approve_plan", "abort"), plan_id="clip-1")
    q2 = st.ask("p2", "plan", "plan 2", ("approve_plan", "abort"), plan_id="clip-2")
    assert q2 != q1
    stale = st.click(a, {"id": "1", "action": "approve_plan", "qid": q1, "plan_id": "clip-1"})
    assert not stale["ok"] and "earlier question" in stale["text"]
    other = st.click(a, {"id": "2", "action": "approve_plan", "qid": q2, "plan_id": "clip-1"})
    assert not other["ok"] and "not the plan under review (clip-2)" in other["text"]
    assert st.answer(q2) is None


def test_the_same_click_sent_again_gets_its_first_answer_and_acts_once():
    st = Station(ORDER)
    a = st.connect(PAGE_A, "127.0.0.1")
    qid = st.ask("t", "target", "target", ("adjust",))
    first = st.click(a, {"id": "c7", "action": "adjust", "qid": qid, "shift_mm": 5})
    again = st.click(a, {"id": "c7", "action": "adjust", "qid": qid, "shift_mm": 5})
    assert first == again and first["ok"]
    assert st.answer(qid).shift_mm == 5 and st.answer(qid) is None


def test_stop_is_taken_from_every_page_and_a_lost_controller_stops_a_motion():
    st, switch = Station(ORDER), StopSwitch()
    st.attach_stop(switch)
    a, b = st.connect(PAGE_A, "127.0.0.1"), st.connect(PAGE_B, "10.0.0.2")
    assert st.stop(b)["ok"] and switch.pressed_by() == "page:2@10.0.0.2"
    assert st.snapshot(a)["word"] == "STOPPED"
    switch.release()
    st.observe(SimpleNamespace(mode="review_plan", clip=None, records=(), reason="", outcome=""), 1.0)
    st.disconnect(a)
    assert not switch.pressed()  # not moving: the gate holds at its question
    a = st.connect(PAGE_A, "127.0.0.1")
    assert st.controls(a)  # the controlling page, reconnected, controls again
    st.observe(SimpleNamespace(mode="execute", clip=None, records=(), reason="", outcome=""), 2.0)
    st.disconnect(a)
    assert switch.pressed() and "page:1@127.0.0.1 (connection lost)" == switch.pressed_by()


def test_take_control_only_while_the_controlling_page_is_away():
    st = Station(ORDER)
    a, b = st.connect(PAGE_A, "127.0.0.1"), st.connect(PAGE_B, "127.0.0.1")
    assert not st.take_control(b)["ok"]
    st.disconnect(a)
    assert st.take_control(b)["ok"] and st.controls(b)
    a = st.connect(PAGE_A, "127.0.0.1")
    assert not st.controls(a)  # the page that took control keeps it


# ---- the WebOperator the gate asks --------------------------------------------------------------------------

def test_web_operator_answers_none_until_a_click_then_a_decision_carrying_its_page():
    from lapclip.systems.operator.station.web_operator import WebOperator

    op = WebOperator(OperatorConfig(max_clips=2))
    st = op.station
    a = st.connect(PAGE_A, "127.0.0.1")
    target = _target()
    assert op.review_target(target, None) is None
    qid = st.snapshot(a)["question"]["qid"]
    assert st.click(a, {"id": "1", "action": "adjust", "qid": qid, "shift_mm": 5})["ok"]
    d = op.review_target(target, None)
    assert (d.action, d.shift_m, d.by) == ("adjust", pytest.approx(0.005), "page:1@127.0.0.1")
    assert st.snapshot(a)["last_click"]["text"] == "adjusted +5 mm"
    # The plan review: approve names the plan id on the screen.
    op.observe(SimpleNamespace(mode="review_plan", clip=("cystic_duct", 0), records=(), reason="", outcome=""), 3.0)
    plan = _plan("clip-9")
    assert op.review_plan(plan) is None
    snap = st.snapshot(a)
    assert snap["question"]["plan_id"] == "clip-9" and snap["word"] == "plan review"
    assert snap["clip"] == {"vessel": "cystic_duct", "index": 0, "n": 1, "of": 2}
    st.click(a, {"id": "2", "action": "approve_plan", "qid": snap["question"]["qid"], "plan_id": "clip-9"})
    d = op.review_plan(plan)
    assert (d.action, d.plan_id, d.by) == ("approve", "clip-9", "page:1@127.0.0.1")
    # The gate moved on: the question leaves the page, a click now says why it is ignored.
    op.observe(SimpleNamespace(mode="execute", clip=("cystic_duct", 0), records=(), reason="", outcome=""), 3.1)
    snap = st.snapshot(a)
    assert snap["question"] is None and snap["word"] == "MOVING"
    ack = st.click(a, {"id": "3", "action": "approve_plan", "qid": 0, "plan_id": "clip-9"})
    assert ack["text"] == "click ignored: no plan under review"


def test_web_operator_offers_only_approve_or_end_for_a_retraction_and_close_or_not_at_the_target():
    from lapclip.systems.operator.station.web_operator import WebOperator

    op = WebOperator(OperatorConfig())
    a = op.station.connect(PAGE_A, "127.0.0.1")
    op.observe(SimpleNamespace(mode="planning_retract", clip=None, records=(), reason="", outcome=""), 1.0)
    op.review_plan(_plan("retract-1"))
    assert op.station.snapshot(a)["question"]["actions"] == ["approve_plan", "abort"]
    op.observe(SimpleNamespace(mode="close", clip=None, records=(), reason="", outcome=""), 2.0)
    assert op.close_clip(_target()) is None
    q = op.station.snapshot(a)["question"]
    assert q["actions"] == ["close", "decline", "abort"]
    op.station.click(a, {"id": "1", "action": "close", "qid": q["qid"]})
    assert op.close_clip(_target()) is True and op.decided_by == "page:1@127.0.0.1"


# ---- the app over its WebSocket (Starlette's TestClient) -------------------------------------------------------

def _client(station, **kw):
    from starlette.testclient import TestClient

    from lapclip.systems.operator.station.server import make_app

    return TestClient(make_app(station, hosts=["testserver"], **kw))


def _until(ws, predicate, n=200):
    for _ in range(n):
        msg = ws.receive_json()
        if predicate(msg):
            return msg
    raise AssertionError("no such message")


def test_the_page_gets_the_state_on_connection_and_each_click_is_acknowledged():
    st = Station(ORDER, limit_s=100.0)
    st.observe(SimpleNamespace(mode="review_plan", clip=("cystic_duct", 1), records=(), reason="", outcome=""), 40.0)
    qid = st.ask("p", "plan", "motion clip-1: 2.5 s", ("approve_plan", "abort"), plan_id="clip-1")
    client = _client(st)
    page = client.get("/")
    assert page.status_code == 200 and "STOP" in page.text
    assert page.headers["x-frame-options"] == "DENY" and page.headers["referrer-policy"] == "no-referrer"
    assert client.get("/assets/page.js").status_code == 200
    with client.websocket_connect(f"/ws?page={PAGE_A}") as ws:
        snap = ws.receive_json()
        assert snap["type"] == "state" and snap["word"] == "plan review" and snap["role"] == "control"
        assert snap["question"]["qid"] == qid and snap["time_left_s"] == 60
        assert snap["clip"]["n"] == 2 and snap["clip"]["of"] == 2
        ws.send_json({"type": "click", "id": "k1", "action": "close", "qid": qid})
        ack = _until(ws, lambda m: m["type"] == "ack")
        assert ack == {"type": "ack", "id": "k1", "ok": False, "text": "click ignored: the jaws are not at a target"}
        ws.send_json({"type": "click", "id": "k2", "action": "approve_plan", "qid": qid, "plan_id": "clip-1"})
        ack = _until(ws, lambda m: m["type"] == "ack")
        assert ack["ok"] and ack["id"] == "k2"
        assert _until(ws, lambda m: m["type"] == "state" and m["pending"])["pending"]["action"] == "approve_plan"
    # The page went away; the click is not lost: the gate takes it, and a reconnecting page sees everything.
    click = st.answer(qid)
    assert click.action == "approve_plan" and click.by == "page:1@testclient"
    st.answered(click, "approved motion clip-1: moving")
    with client.websocket_connect(f"/ws?page={PAGE_A}") as ws:
        snap = ws.receive_json()
        assert snap["role"] == "control" and snap["last_click"]["text"] == "approved motion clip-1: moving"
        assert snap["question"] is None and snap["pending"] is None  # answered: off the page


def test_a_second_page_is_read_only_and_told_so():
    st = Station(ORDER)
    qid = st.ask("t", "target", "target", ("approve_target", "abort"))
    client = _client(st)
    with client.websocket_connect(f"/ws?page={PAGE_A}") as first, \
            client.websocket_connect(f"/ws?page={PAGE_B}") as second:
        assert first.receive_json()["role"] == "control"
        snap = second.receive_json()
        assert snap["role"] == "read-only" and snap["controller"] == "page:1@testclient"
        second.send_json({"type": "click", "id": "z", "action": "approve_target", "qid": qid})
        ack = _until(second, lambda m: m["type"] == "ack")
        assert not ack["ok"] and "read-only" in ack["text"]
        second.send_json({"type": "take_control", "id": "t"})
        assert "is connected and controls" in _until(second, lambda m: m["type"] == "ack")["text"]
    assert st.answer(qid) is None


def test_with_the_opt_in_a_client_without_the_token_is_refused():
    from starlette.websockets import WebSocketDisconnect

    st = Station(ORDER)
    client = _client(st, token="s3cret-token")
    assert client.get("/").status_code == 403
    assert client.get("/?token=wrong").status_code == 403
    assert client.get("/?token=s3cret-token").status_code == 200
    with pytest.raises(WebSocketDisconnect):
        with client.websocket_connect(f"/ws?page={PAGE_A}") as ws:
            ws.receive_json()
    with client.websocket_connect(f"/ws?page={PAGE_A}&token=s3cret-token") as ws:
        assert ws.receive_json()["role"] == "control"


def test_another_site_or_host_name_cannot_reach_the_page():
    from starlette.websockets import WebSocketDisconnect

    client = _client(Station(ORDER))
    assert client.get("/", headers={"host": "evil.example"}).status_code == 400  # DNS rebinding
    with pytest.raises(WebSocketDisconnect):
        with client.websocket_connect(f"/ws?page={PAGE_A}", headers={"origin": "http://evil.example"}) as ws:
            ws.receive_json()
    with client.websocket_connect(f"/ws?page={PAGE_A}", headers={"origin": "http://testserver"}) as ws:
        assert ws.receive_json()["type"] == "state"


def test_a_silent_page_is_disconnected_and_a_motion_stops():
    st, switch = Station(ORDER), StopSwitch()
    st.attach_stop(switch)
    st.observe(SimpleNamespace(mode="retract", clip=None, records=(), reason="", outcome=""), 1.0)
    client = _client(st, heartbeat_s=0.3)
    with client.websocket_connect(f"/ws?page={PAGE_A}") as ws:
        ws.receive_json()
        t0 = time.monotonic()
        while not switch.pressed() and time.monotonic() - t0 < 5:
            time.sleep(0.05)
    assert switch.pressed() and "no word from the page" in switch.pressed_by()


# ---- access: this machine only unless asked ------------------------------------------------------------------

def test_listen_is_loopback_unless_opted_in():
    from lapclip.systems.operator.station.access import page_access, resolve_listen

    assert resolve_listen("lo") == "127.0.0.1" and resolve_listen("localhost") == "127.0.0.1"
    with pytest.raises(ValueError, match="every interface"):
        resolve_listen("0.0.0.0")
    with pytest.raises(ValueError, match="neither an IPv4 address nor an interface"):
        resolve_listen("no-such-if0")
    with pytest.raises(ValueError, match="allow_remote"):
        OperatorConfig(listen="10.1.2.3").validate()
    address, hosts, token = page_access(OperatorConfig())
    assert (address, token) == ("127.0.0.1", None)
    address, hosts, token = page_access(OperatorConfig(listen="127.0.0.1", allow_remote=True))
    assert len(token) >= 32 and hosts == ["127.0.0.1"]


def test_the_served_page_binds_loopback_and_stops():
    import urllib.request

    from lapclip.systems.operator.station.web_operator import WebOperator

    op = WebOperator(OperatorConfig(port=0))
    url = op.start()
    try:
        assert url.startswith("http://127.0.0.1:") and op.server._sock.getsockname()[0] == "127.0.0.1"
        with urllib.request.urlopen(url, timeout=5) as r:
            assert r.status == 200 and b"STOP" in r.read()
    finally:
        op.close(linger_s=0.0)
    with pytest.raises(OSError):
        urllib.request.urlopen(url, timeout=2)


def test_the_plan_preview_draws_the_shaft_as_a_tube_through_the_trocar_and_clears_it():
    from lapclip.systems.operator.station.web_operator import WebOperator

    class Recorder:
        def __init__(self):
            self.meshes, self.lines, self.deleted = {}, [], []

        def SetTriangleMesh(self, path, vertices, faces, rgba, *a, **k):
            self.meshes[path] = np.asarray(vertices).T      # (3, N) in Meshcat

        def SetLine(self, path, *a, **k):
            self.lines.append(path)

        def SetObject(self, path, *a, **k):
            pass

        def SetTransform(self, *a, **k):
            pass

        def Delete(self, path):
            self.deleted.append(path)

    m = Recorder()
    p_WR = np.array([0.4, 0.0, 0.3])
    op = WebOperator(OperatorConfig(), meshcat=m, p_WR=p_WR)
    plan = _plan("clip-7")
    plan = Plan(**{**plan.__dict__, "p_WT": np.array([[0.5, 0.0, 0.1], [0.5, 0.0, 0.05]])})
    op._preview(plan)
    shaft = m.meshes["operator/plan_preview/shaft"]
    assert not [p for p in m.lines if p.endswith("shaft")]
    # the tube runs from the jaws through the trocar, as thick as the shaft (5 mm radius)
    axis = (p_WR - plan.p_WT[-1]) / np.linalg.norm(p_WR - plan.p_WT[-1])
    rel = shaft - plan.p_WT[-1]
    radial = rel - np.outer(rel @ axis, axis)
    np.testing.assert_allclose(np.linalg.norm(radial[:-2], axis=1), 0.005, rtol=1e-6)   # (then the caps' centres)
    assert (rel @ axis).max() > np.linalg.norm(p_WR - plan.p_WT[-1])
    op._clear_preview()
    assert "operator/plan_preview" in m.deleted
