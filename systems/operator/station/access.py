"""Who can reach the operator's page and the Meshcat view: this machine only, unless asked.

By default the page and the embedded Meshcat listen on 127.0.0.1 (nothing outside this machine can connect)
and need no token. The opt-in (``operator: {listen: IFACE_OR_ADDRESS, allow_remote: true}``, or
``lapclip simulate/run --listen IFACE_OR_ADDRESS``) opens both on that one interface or address (never on
every interface) and the page then requires a token (``secrets.token_urlsafe``), printed once on the
terminal as part of the URL. The Meshcat view has no access control of its own: it carries no controls
(the page's buttons are the only ones), and is opened beyond loopback only with that same opt-in.
docs/architecture.md, "The operator's station".
"""

from __future__ import annotations

import ipaddress
import secrets
import socket

LOOPBACK = "127.0.0.1"


def _interface_ipv4(name: str) -> str:
    """The IPv4 address of network interface ``name`` (Linux SIOCGIFADDR); raises ValueError."""
    import fcntl
    import struct

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            packed = fcntl.ioctl(s.fileno(), 0x8915, struct.pack("256s", name.encode()[:15]))  # SIOCGIFADDR
        except OSError:
            raise ValueError(f"interface '{name}' has no IPv4 address") from None
    return socket.inet_ntoa(packed[20:24])


def resolve_listen(name: str) -> str:
    """The IPv4 address that ``name`` (an address of this host, or an interface name) means; raises ValueError
    (one line) for every interface at once (0.0.0.0), IPv6, or a name that is no interface here."""
    name = str(name).strip()
    if name in ("", "localhost"):
        return LOOPBACK
    try:
        ip = ipaddress.ip_address(name)
    except ValueError:
        ip = None
    if ip is not None:
        if ip.version != 4:
            raise ValueError(f"operator.listen: '{name}' is IPv6; give an IPv4 address or an interface name")
        if ip.is_unspecified:
            raise ValueError("operator.listen: 0.0.0.0 would open the page on every interface; name one "
                             "interface or address")
        return str(ip)
    names = [n for _, n in socket.if_nameindex()]
    if name not in names:
        raise ValueError(f"operator.listen: '{name}' is neither an IPv4 address nor an interface of this host "
                         f"(interfaces: {', '.join(names)})")
    return _interface_ipv4(name)


def is_loopback(address: str) -> bool:
    try:
        return ipaddress.ip_address(address).is_loopback
    except ValueError:
        return False


def page_access(config) -> tuple[str, list[str], str | None]:
    """(address to bind, host names the page answers to, token or None) for an OperatorConfig.

    Without ``allow_remote`` the page is on 127.0.0.1 and needs no token; with it, on the address
    ``listen`` resolves to, with a new token."""
    if not config.allow_remote:
        address = resolve_listen(config.listen)
        if not is_loopback(address):
            raise ValueError(f"operator.listen '{config.listen}' is reachable from other machines: set "
                             "operator.allow_remote (lapclip simulate/run --listen), which requires a token")
        return address, [address, "localhost"], None
    address = resolve_listen(config.listen)
    return address, [address], secrets.token_urlsafe(24)


def meshcat_host(config) -> str:
    """The address the run's Meshcat listens on: loopback unless the page's opt-in opens it elsewhere."""
    if getattr(config, "kind", "") == "page" and getattr(config, "allow_remote", False):
        return resolve_listen(config.listen)
    return LOOPBACK


def start_meshcat(host: str = LOOPBACK):
    """A Drake Meshcat listening on ``host`` only (Drake's own default, "*", is every interface)."""
    from pydrake.geometry import Meshcat, MeshcatParams

    params = MeshcatParams()
    params.host = host
    return Meshcat(params)
