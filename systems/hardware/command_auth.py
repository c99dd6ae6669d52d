"""Who may move the arm: the command tag, the shared key, and how far a bus reaches.

The workstation (the hardware station's ``CommandGuard``, diagrams/hardware.py) and the robot-side driver
(``franka_driver.FrankaDriver``) share a secret key, a file named by ``LcmContract.key_file`` and by
``lapclip driver --key-file``. Every PANDA_COMMAND then carries a tag (docs/reference/hardware.md, "The
command tag"):

    wire bytes = lcmt_panda_command.encode()  +  b"LCT1"  +  HMAC-SHA256(key, b"LCT1" + channel + encoded)

The message type stays drake-franka-driver's: the tag is a trailer after the encoded message, which LCM's
decoders (Python and C++) do not read, so lcm-spy and drake-franka-driver still decode the command. The
HMAC covers the whole encoded message, ``utime`` included, and the channel name (a status or another
robot's command cannot be passed off as this one). The driver keeps the newest accepted ``utime`` and
refuses any command not newer (a replay), besides the contract's expiry window.

A tag is required whenever the bus can leave the host (``bus_reach``: multicast with ttl > 0, TCP to
another address); on a host-only bus (memq://, udpm with ttl=0) it is optional, as drake-franka-driver's
peers expect, and then any local process can command the arm (the driver says so at start).

Pure functions, tested alone (tests/test_driver_auth.py).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import os
import stat
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

TAG_MAGIC = b"LCT1"
TAG_BYTES = len(TAG_MAGIC) + hashlib.sha256().digest_size
MIN_KEY_BYTES = 32
LCM_PROVIDERS = ("memq", "udpm", "tcpq")


class KeyFileError(ValueError):
    """A key file that cannot be used (missing, too short, readable by others)."""


def load_key(path: str | Path) -> bytes:
    """The key in ``path``: its bytes without surrounding whitespace (e.g. ``openssl rand -hex 32``).

    Raises:
        ValueError: missing file, fewer than 32 bytes, or readable by the group or others (as ssh refuses
        such a private key: a key others can read authenticates them too).
    """
    p = Path(path)
    try:
        mode = p.stat().st_mode
        data = p.read_bytes().strip()
    except FileNotFoundError:
        raise KeyFileError(f"key file {p} does not exist (make one: umask 077; openssl rand -hex 32 > {p})") from None
    except OSError as e:
        raise KeyFileError(f"cannot read key file {p}: {e.strerror or e}") from None
    if not stat.S_ISREG(mode):
        raise KeyFileError(f"key file {p} is not a regular file")
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(f"key file {p} is readable by others (mode {stat.S_IMODE(mode):03o}): chmod 600 {p}")
    if len(data) < MIN_KEY_BYTES:
        raise KeyFileError(f"key file {p} holds {len(data)} bytes, fewer than {MIN_KEY_BYTES} "
                        f"(make one: openssl rand -hex 32 > {p})")
    return data


def _mac(key: bytes, channel: str, body: bytes) -> bytes:
    return hmac.new(key, TAG_MAGIC + channel.encode() + b"\0" + body, hashlib.sha256).digest()


def sign(key: bytes, channel: str, body: bytes) -> bytes:
    """The wire bytes of the encoded command ``body`` on ``channel``: the body and its tag."""
    return body + TAG_MAGIC + _mac(key, channel, body)


def split(data: bytes) -> tuple[bytes, bytes | None]:
    """(encoded message, its tag) of wire bytes; the tag is None when there is none."""
    if len(data) > TAG_BYTES and data[-TAG_BYTES:-TAG_BYTES + len(TAG_MAGIC)] == TAG_MAGIC:
        return data[:-TAG_BYTES], data[-TAG_BYTES + len(TAG_MAGIC):]
    return data, None


def verify(key: bytes, channel: str, body: bytes, tag: bytes | None) -> str:
    """'ok', 'untagged' or 'wrong tag' for ``body`` with ``tag`` on ``channel`` (constant-time compare)."""
    if tag is None:
        return "untagged"
    return "ok" if hmac.compare_digest(tag, _mac(key, channel, body)) else "wrong tag"


def bus_reach(url: str) -> str:
    """How far an LCM URL carries a message: 'process' (memq://), 'host' (udpm ttl=0, tcpq to loopback),
    'link' (udpm ttl=1: the hosts on this host's links) or 'network' (ttl > 1, tcpq to another address).

    Raises:
        ValueError: a URL LCM would not accept (unknown provider, no group:port, a ttl out of 0-255, a
        udpm address that is not multicast, an unknown option).
    """
    parts = urlsplit(url)
    scheme = parts.scheme
    if scheme not in LCM_PROVIDERS:
        raise ValueError(f"{url!r}: unknown provider {scheme or '(none)'!r} (memq://, "
                         "udpm://GROUP:PORT?ttl=N or tcpq://HOST:PORT)")
    if scheme == "memq":
        return "process"
    try:
        host, port = parts.hostname, parts.port
    except ValueError:
        host, port = None, None
    if not host or port is None or not 0 < port < 65536:
        raise ValueError(f"{url!r}: needs ADDRESS:PORT, e.g. udpm://239.255.76.67:7667?ttl=0")
    try:
        options = parse_qs(parts.query, keep_blank_values=True, strict_parsing=bool(parts.query))
    except ValueError:
        raise ValueError(f"{url!r}: cannot read its options {parts.query!r}") from None
    allowed = {"ttl", "recv_buf_size", "transmit_only"} if scheme == "udpm" else set()
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ValueError(f"{url!r}: unknown option {unknown[0]!r}")
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        address = None
    if scheme == "tcpq":
        local = host == "localhost" or (address is not None and address.is_loopback)
        return "host" if local else "network"
    if address is None or not address.is_multicast:
        raise ValueError(f"{url!r}: udpm needs a multicast group address (224.0.0.0/4), got {host!r}")
    ttl_text = options.get("ttl", ["0"])[-1]
    try:
        ttl = int(ttl_text)
    except ValueError:
        ttl = -1
    if not 0 <= ttl <= 255:
        raise ValueError(f"{url!r}: ttl must be an integer in 0-255, got {ttl_text!r}")
    return "host" if ttl == 0 else "link" if ttl == 1 else "network"


def leaves_host(url: str) -> bool:
    """Whether a message on ``url`` can reach another host (``bus_reach``)."""
    return bus_reach(url) in ("link", "network")


REACH_WORDS = {"process": "this process only", "host": "this host only",
               "link": "this host's links (ttl=1: the robot PC on a direct cable)",
               "network": "other networks (ttl > 1, or another host)"}


def describe_bus(url: str) -> str:
    """One phrase for a log line: the URL and who can hear it."""
    return f"{url} (reaches {REACH_WORDS[bus_reach(url)]})"


def key_or_refusal(url: str, key_file: str, flag: str) -> bytes | None:
    """The key for a bus (None when none is named and the bus stays on the host).

    Raises:
        ValueError: the bus can leave the host and no key is named (``flag`` says which setting names it),
        or the key file cannot be used.
    """
    if key_file:
        return load_key(os.path.expanduser(key_file))
    if leaves_host(url):
        raise ValueError(f"the LCM bus {describe_bus(url)} can leave this host, so anyone on that network "
                         f"could command the arm: name the shared key with {flag} (docs/guide.md, "
                         "\"Two PCs\"), or keep the bus on this host (ttl=0)")
    return None
