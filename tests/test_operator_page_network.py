"""Who can reach the operator's page: this machine only by default; with the opt-in, one interface and the token.

The bound addresses are read back from the kernel (``ss -ltn``). The opt-in case puts a client in a network
namespace this test creates, joined to this host by a veth pair on a /30 of its own (ip netns, iproute2): the
namespace has no other link and no route, so no traffic can go to any other address; the namespace and the
pair are removed at the end, whatever happens. Skips, with the reason, when not root or without ip netns.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import urllib.error
import urllib.request

import pytest

from lapclip.systems.operator.config import OperatorConfig


def _listening() -> list[str]:
    """Local address:port of every listening TCP socket, from the kernel."""
    out = subprocess.run(["ss", "-Hltn"], capture_output=True, text=True, timeout=10, check=True).stdout
    return [line.split()[3] for line in out.splitlines() if len(line.split()) >= 4]


def _bound(port: int) -> list[str]:
    return [a.rpartition(":")[0] for a in _listening() if a.rpartition(":")[2] == str(port)]


def _only_on(address: str, port: int) -> bool:
    """Something listens on address:port and nothing on every interface at that port (another process may
    hold the same port on another address: Meshcat takes the first free one from 7000)."""
    bound = _bound(port)
    return address in bound and not any(a in ("0.0.0.0", "*", "[::]", "::") for a in bound)


@pytest.mark.skipif(shutil.which("ss") is None, reason="ss (iproute2) not installed")
def test_by_default_the_page_and_the_meshcat_view_listen_on_loopback_only():
    from lapclip.systems.operator.station.access import meshcat_host, start_meshcat
    from lapclip.systems.operator.station.web_operator import WebOperator

    op = WebOperator(OperatorConfig(kind="page", port=0))
    url = op.start()
    try:
        assert op.token is None and url.startswith("http://127.0.0.1:")
        assert _bound(op.server.port) == ["127.0.0.1"], _listening()
    finally:
        op.close(linger_s=0.0)
    # The Meshcat of a run (a plain simulate records replay.html through one; the page embeds it).
    assert meshcat_host(OperatorConfig()) == "127.0.0.1" == meshcat_host(OperatorConfig(kind="page"))
    meshcat = start_meshcat(meshcat_host(OperatorConfig()))
    assert _only_on("127.0.0.1", meshcat.port()), _listening()


def _ip(*args, ns: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    cmd = (["ip", "netns", "exec", ns] if ns else []) + list(args)
    return subprocess.run(cmd, capture_output=True, text=True, timeout=20, check=check)


def _netns_or_skip(name: str) -> None:
    if os.geteuid() != 0:
        pytest.skip("needs root for ip netns (a network namespace and a veth pair)")
    if shutil.which("ip") is None:
        pytest.skip("ip (iproute2) not installed (make system-packages installs it)")
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True, timeout=20)
    if r.returncode != 0:
        pytest.skip(f"ip netns add failed here: {r.stderr.strip()}")


_CLIENT = """
import json, sys, urllib.request, urllib.error
def get(url):
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code
    except OSError as e:
        return type(e).__name__
base, token, meshcat = sys.argv[1], sys.argv[2], sys.argv[3]
out = {"no_token": get(base + "/"), "wrong": get(base + "/?token=x" + token[:4]),
       "token": get(base + "/?token=" + token), "ws_no_token": get(base + "/ws?page=abcdefgh12"),
       "meshcat": get(meshcat)}
try:
    from websockets.sync.client import connect
    try:
        with connect(base.replace("http", "ws") + "/ws?page=abcdefgh12", open_timeout=5) as ws:
            out["ws"] = "open without the token"
    except Exception as e:
        out["ws"] = type(e).__name__ + ": " + str(e)[:80]
    with connect(base.replace("http", "ws") + "/ws?page=abcdefgh12&token=" + token, open_timeout=5) as ws:
        out["ws_token"] = json.loads(ws.recv(timeout=5))["me"]
except Exception as e:
    out["ws_token"] = "error " + repr(e)[:120]
print(json.dumps(out))
"""


def test_with_the_opt_in_a_client_in_another_namespace_needs_the_token():
    from lapclip.systems.operator.station.access import meshcat_host, start_meshcat
    from lapclip.systems.operator.station.web_operator import WebOperator

    tag = f"{os.getpid() % 100000}"
    ns, host_if, ns_if = f"lapclip-t{tag}", f"lcvh{tag}", f"lcvn{tag}"
    octet = 1 + os.getpid() % 250
    host_ip, ns_ip = f"10.231.{octet}.1", f"10.231.{octet}.2"
    _netns_or_skip(ns)
    op = None
    try:
        _ip("ip", "link", "add", host_if, "type", "veth", "peer", "name", ns_if)
        _ip("ip", "link", "set", ns_if, "netns", ns)
        _ip("ip", "addr", "add", f"{host_ip}/30", "dev", host_if)
        _ip("ip", "link", "set", host_if, "up")
        _ip("ip", "addr", "add", f"{ns_ip}/30", "dev", ns_if, ns=ns)
        _ip("ip", "link", "set", ns_if, "up", ns=ns)
        _ip("ip", "link", "set", "lo", "up", ns=ns)
        routes = _ip("ip", "-4", "route", "show", ns=ns).stdout
        assert "default" not in routes  # the client can reach the veth's /30 and nothing else

        config = OperatorConfig(kind="page", listen=host_if, allow_remote=True, port=0)
        op = WebOperator(config, meshcat=start_meshcat(meshcat_host(config)))
        url = op.start()
        assert url.startswith(f"http://{host_ip}:") and f"token={op.token}" in url
        assert _bound(op.server.port) == [host_ip], _listening()
        meshcat_url = op.meshcat.web_url()
        assert meshcat_url.startswith(f"http://{host_ip}:") and _only_on(host_ip, op.meshcat.port()), _listening()
        with pytest.raises(urllib.error.URLError):  # not on loopback any more
            urllib.request.urlopen(f"http://127.0.0.1:{op.server.port}/", timeout=3)

        r = _ip(sys.executable, "-c", _CLIENT, op.server.url, op.token, meshcat_url, ns=ns, check=False)
        assert r.returncode == 0, r.stderr
        import json

        got = json.loads(r.stdout.strip().splitlines()[-1])
        assert got["no_token"] == 403 and got["wrong"] == 403 and got["token"] == 200, got
        assert got["ws_no_token"] in (400, 403, 404) and "403" in got["ws"], got
        assert got["ws_token"] == f"page:1@{ns_ip}", got
        assert got["meshcat"] == 200, got  # the view (no controls in it) follows the page's opt-in
    finally:
        if op is not None:
            op.close(linger_s=0.0)
        subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=20)
        subprocess.run(["ip", "link", "del", host_if], capture_output=True, timeout=20)
    assert ns not in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=20).stdout
