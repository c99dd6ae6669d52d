// The operator's page: shows the station's state (server.py's protocol) and sends clicks, each acknowledged.
"use strict";

const params = new URLSearchParams(location.search);
const token = params.get("token") || "";

function randomId() {
  const bytes = new Uint8Array(12);
  crypto.getRandomValues(bytes);  // (available on plain http too, unlike crypto.randomUUID)
  return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}

// The page id stays with this tab across reloads: a reloading page keeps control.
const pageId = sessionStorage.getItem("lapclip-page") || randomId();
sessionStorage.setItem("lapclip-page", pageId);
let seq = Number(sessionStorage.getItem("lapclip-seq") || "0");

let ws = null;
let connected = false;
let state = null;
let lastShared = "";
const outbox = new Map();  // click id -> message, until acknowledged (sent again after a reconnection)
const seen = [];  // every state word this page has shown, in order (window.lapclipSeen: for a look back)
window.lapclipSeen = seen;

const $ = (id) => document.getElementById(id);

function setText(el, text) { if (el.textContent !== text) el.textContent = text; }

function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const url = `${proto}://${location.host}/ws?page=${pageId}` + (token ? `&token=${encodeURIComponent(token)}` : "");
  ws = new WebSocket(url);
  ws.onopen = () => {
    connected = true;
    for (const msg of outbox.values()) ws.send(JSON.stringify(msg));
  };
  ws.onmessage = (event) => {
    const msg = JSON.parse(event.data);
    if (msg.type === "state") { state = msg; render(); }
    else if (msg.type === "ack") { onAck(msg); }
  };
  ws.onclose = () => {
    connected = false;
    ws = null;
    render();
    setTimeout(connect, 1000);
  };
}

function send(msg) {
  seq += 1;
  sessionStorage.setItem("lapclip-seq", String(seq));
  msg.id = `${pageId}-${seq}`;
  outbox.set(msg.id, msg);
  if (ws && connected) ws.send(JSON.stringify(msg));
  return msg.id;
}

function onAck(msg) {
  outbox.delete(msg.id);
  showLast(msg.text, msg.ok);
}

function showLast(text, ok) {
  const el = $("last-click");
  setText(el, text);
  el.classList.toggle("refused", !ok);
}

function click(action, extra) {
  if (!state || !state.question) {
    showLast("click ignored: nothing is asked now", false);
    return;
  }
  send(Object.assign({type: "click", action: action, qid: state.question.qid,
                      plan_id: state.question.plan_id || ""}, extra || {}));
}

function stop() {
  $("stop").classList.add("pressed");
  send({type: "stop"});
  if (!connected) showLast("STOP could not reach the robot yet (disconnected): use the robot's emergency stop", false);
}

function minutes(s) {
  const m = Math.floor(s / 60);
  return `${m}:${String(Math.floor(s % 60)).padStart(2, "0")}`;
}

function escape(text) {
  return String(text).replace(/[&<>"]/g, (ch) => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;"})[ch]);
}

function render() {
  const live = Boolean(connected && state);  // connected, and the first state has come
  const s = live ? state : {};
  const st = $("state");
  const key = live ? s.state : "disconnected";
  const word = live ? s.word : "disconnected";
  if (seen[seen.length - 1] !== word) seen.push(word);
  setText(st, word);
  st.className = `state-${key}`;
  st.dataset.state = key;
  $("stop").classList.toggle("pressed", Boolean(s.stop && s.stop.pressed));
  if (!live) {
    setText($("reason"), "no connection to lapclip: the gate holds; this page reconnects by itself");
  } else if (s.stop && s.stop.pressed) {
    const more = s.reason && !s.reason.includes(s.stop.by) ? ` (${s.reason})` : "";
    setText($("reason"), `STOP pressed by ${s.stop.by}: the arm holds${more}`);
  } else {
    setText($("reason"), s.ended ? `the run has ended: ${s.ended}` : s.reason || "");
  }
  const c = s.clip;
  setText($("clip"), c ? `${c.vessel === "cystic_duct" ? "duct" : "artery"} ${c.index} (${c.n} of ${c.of})` : "-");
  setText($("time-left"), s.time_left_s == null ? "-" : minutes(s.time_left_s));
  const role = $("role");
  if (!live) {
    setText(role, "disconnected");
    role.className = "role-none";
  } else if (s.role === "control") {
    setText(role, `this page controls (${s.me})`);
    role.className = "role-control";
  } else {
    setText(role, `READ-ONLY: ${s.controller} controls` + (s.controller_connected ? "" : " (now disconnected)")
            + `; this page is ${s.me}`);
    role.className = "role-read-only";
  }
  const take = $("take-control");
  take.hidden = !(live && s.role !== "control");
  take.disabled = !(live && s.role !== "control" && !s.controller_connected);
  const q = s.question;
  setText($("question"), live ? (q ? q.text : "nothing to decide now") : "-");
  const allowed = new Set(live && q && s.role === "control" && !s.pending ? q.actions : []);
  for (const b of document.querySelectorAll("#buttons button")) b.disabled = !allowed.has(b.dataset.action);
  setText($("pending"), live && s.pending ? `carrying out: ${s.pending.action.replace("_", " ")}` : "");
  const shared = JSON.stringify(s.last_click || null);
  if (live && shared !== lastShared) {
    lastShared = shared;
    if (s.last_click) showLast(`${s.last_click.text} (${s.last_click.by})`, s.last_click.ok);
  }
  const body = document.querySelector("#clips tbody");
  const rows = (s.clips || []).map((r) => `<tr class="${r.current ? "current" : ""}"><td>${escape(r.name)}</td>` +
                                         `<td>${escape(r.result + (r.reason ? ": " + r.reason : ""))}</td></tr>`).join("");
  if (live && body.dataset.rows !== rows) { body.innerHTML = rows; body.dataset.rows = rows; }
  const view = $("view");
  if (s.meshcat_url && view.dataset.src !== s.meshcat_url) { view.src = s.meshcat_url; view.dataset.src = s.meshcat_url; }
}

const KEYS = {a: null, w: "swap", c: "close", d: "decline", b: "retract", r: "reacquire", s: "skip"};

// Space is STOP only: never also the click of a focused button (which browsers make on its keyup).
document.addEventListener("keyup", (e) => { if (e.key === " ") e.preventDefault(); });

document.addEventListener("keydown", (e) => {
  if (e.key === " " || e.key === "Escape") { e.preventDefault(); if (!e.repeat) stop(); return; }
  if (e.repeat || e.ctrlKey || e.metaKey || e.altKey) return;
  const key = e.key.toLowerCase();
  let action = null;
  let extra = {};
  if (key === "a") {
    action = state && state.question && state.question.actions.includes("approve_plan") ? "approve_plan" : "approve_target";
  } else if (e.key === "ArrowLeft" || e.key === "ArrowRight") {
    action = "adjust";
    extra = {shift_mm: (e.key === "ArrowLeft" ? -1 : 1) * (e.shiftKey ? 5 : 1)};
  } else if (key === "x" && e.shiftKey) {
    action = "abort";
  } else if (key in KEYS) {
    action = KEYS[key];
  }
  if (!action) return;
  e.preventDefault();
  const button = document.querySelector(`#buttons button[data-action="${action}"]`);
  if (button && button.disabled) { showLast(`key ${e.key}: not asked now`, false); return; }
  click(action, extra);
});

window.addEventListener("DOMContentLoaded", () => {
  for (const b of document.querySelectorAll("#buttons button")) {
    b.addEventListener("click", () => {
      b.blur();  // (a focused button would take the next Space or Enter as a click of its own)
      click(b.dataset.action, b.dataset.mm ? {shift_mm: Number(b.dataset.mm)} : {});
    });
  }
  $("stop").addEventListener("click", () => { $("stop").blur(); stop(); });
  $("take-control").addEventListener("click", () => { $("take-control").blur(); send({type: "take_control"}); });
  setInterval(() => { if (ws && connected) ws.send(JSON.stringify({type: "ping"})); }, 1000);
  render();
  connect();
});
