"""The operator page's web server: a Starlette app on uvicorn, in a thread of its own.

Routes: ``/`` the page (assets/index.html), ``/assets/...`` its script and style, ``/ws`` the page's
WebSocket. Everything the app knows lives in the station.Station it is given (one lock); the diagram never
waits on this thread, nor this thread on the diagram.

The WebSocket protocol (JSON, one object a message):
- page -> server: ``{"type": "click", "id": ID, "action": A, "qid": Q, "plan_id": P, "shift_mm": X}``,
  ``{"type": "stop", "id": ID}``, ``{"type": "take_control", "id": ID}``, ``{"type": "ping"}`` (every second;
  a page silent for ``heartbeat_s`` is taken as disconnected);
- server -> page: ``{"type": "state", ...}`` (station.Station.snapshot: at connection, and on every change)
  and ``{"type": "ack", "id": ID, "ok": bool, "text": ...}`` for each click, STOP or take-control.

Access: the page and the WebSocket answer only to the host names given (a DNS-rebinding page gets 400); a
WebSocket whose Origin is another site is refused (a page on another site cannot click here); with a token
(the opt-in beyond loopback) both refuse a client without it (403). The page may not be framed by another
site, and sends no Referer (the token stays out of the embedded Meshcat's logs).
"""

from __future__ import annotations

import asyncio
import json
import re
import secrets
import socket
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

ASSETS = Path(__file__).resolve().parent / "assets"
_PAGE_ID = re.compile(r"^[A-Za-z0-9_-]{8,64}$")


def make_app(station, *, token: str | None = None, hosts=("127.0.0.1", "localhost"), heartbeat_s: float = 5.0,
             poll_s: float = 0.05):
    """The Starlette app serving ``station`` (see the module docstring).

    Args:
        station: the station.Station shared with the operator.
        token: required of every client when given (compared in constant time).
        hosts: the host names (without port) the app answers to.
        heartbeat_s: a page silent this long is disconnected.
        poll_s: how often each connection looks for a change of the state to send.
    """
    from starlette.applications import Starlette
    from starlette.middleware import Middleware
    from starlette.middleware.trustedhost import TrustedHostMiddleware
    from starlette.responses import FileResponse, PlainTextResponse
    from starlette.routing import Mount, Route, WebSocketRoute
    from starlette.staticfiles import StaticFiles
    from starlette.websockets import WebSocketDisconnect

    hosts = [str(h) for h in hosts]

    def authorized(given) -> bool:
        return token is None or (given is not None and secrets.compare_digest(str(given).encode(), token.encode()))

    def headers() -> dict:
        frame = urlsplit(station.meshcat_url)
        frame_src = f"{frame.scheme}://{frame.netloc}" if frame.netloc else "'none'"
        return {"Cache-Control": "no-store", "X-Frame-Options": "DENY", "Referrer-Policy": "no-referrer",
                "X-Content-Type-Options": "nosniff",
                "Content-Security-Policy": ("default-src 'self'; connect-src 'self'; img-src 'self' data:; "
                                            f"frame-src {frame_src}; frame-ancestors 'none'")}

    async def index(request):
        if not authorized(request.query_params.get("token")):
            return PlainTextResponse("403: this page needs the token printed on the operator's terminal "
                                     "(open the URL printed there)", status_code=403, headers=headers())
        return FileResponse(ASSETS / "index.html", headers=headers())

    async def socket_endpoint(websocket):
        origin = websocket.headers.get("origin")
        page_id = websocket.query_params.get("page", "")
        if (not authorized(websocket.query_params.get("token"))
                or (origin is not None and urlsplit(origin).hostname not in hosts)
                or not _PAGE_ID.match(page_id)):
            await websocket.close(code=1008)  # before accept: the handshake is answered 403
            return
        await websocket.accept()
        address = websocket.client.host if websocket.client else "?"
        conn = station.connect(page_id, address)
        lock = asyncio.Lock()

        async def send(obj):
            async with lock:
                await websocket.send_text(json.dumps(obj))

        async def pump():
            last = None
            while True:
                text = json.dumps(station.snapshot(conn), sort_keys=True)
                if text != last:
                    async with lock:
                        await websocket.send_text(text)
                    last = text
                await asyncio.sleep(poll_s)

        task = asyncio.create_task(pump())
        why = "connection lost"
        try:
            while True:
                try:
                    msg = json.loads(await asyncio.wait_for(websocket.receive_text(), heartbeat_s))
                except TimeoutError:
                    why = f"no word from the page for {heartbeat_s:g} s"
                    break
                station.heartbeat(conn)
                if not isinstance(msg, dict):
                    continue
                kind, ident = msg.get("type"), str(msg.get("id", ""))
                if kind == "click":
                    await send(station.click(conn, msg))
                elif kind == "stop":
                    await send({"type": "ack", "id": ident, **station.stop(conn)})
                elif kind == "take_control":
                    await send({"type": "ack", "id": ident, **station.take_control(conn)})
        except (WebSocketDisconnect, RuntimeError, ValueError):
            pass
        finally:
            task.cancel()
            station.disconnect(conn, why)
        try:
            await websocket.close()
        except (WebSocketDisconnect, RuntimeError):
            pass  # (closed by the page already)

    routes = [Route("/", index), WebSocketRoute("/ws", socket_endpoint),
              Mount("/assets", StaticFiles(directory=ASSETS), name="assets")]
    return Starlette(routes=routes, middleware=[Middleware(TrustedHostMiddleware, allowed_hosts=hosts)])


class PageServer:
    """uvicorn serving ``app`` on ``host:port`` in a daemon thread (port 0: any free port).

    Raises OSError (one line, naming the address) from ``start`` when the address cannot be bound."""

    def __init__(self, app, host: str, port: int):
        self.app, self.host, self.port = app, host, int(port)
        self._server = None
        self._thread = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self, timeout_s: float = 10.0) -> None:
        import uvicorn

        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host, self.port))
        except OSError as e:
            sock.close()
            raise OSError(f"the operator page cannot listen on {self.host}:{self.port}: {e.strerror or e}") from None
        sock.listen(16)
        self.port = sock.getsockname()[1]
        config = uvicorn.Config(self.app, log_config=None, log_level="warning", access_log=False, lifespan="off",
                                ws="websockets-sansio", ws_max_size=1 << 16, timeout_graceful_shutdown=1)
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [sock]}, daemon=True,
                                        name="operator-page")
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise OSError(f"the operator page's server did not start on {self.url}")
            time.sleep(0.02)
        self._sock = sock

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._server is None:
            return
        self._server.should_exit = True
        self._thread.join(timeout_s)
        self._sock.close()
        self._server = None
