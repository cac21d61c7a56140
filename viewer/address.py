"""Where the viewer listens: host and port checked before the server starts.

viser tries the next port on any OSError, up to 1000 times, and never returns if none binds (an
unresolvable or foreign host); an out-of-range port kills its server thread the same way. So the
viewer resolves the host and finds a free port itself first, then hands viser an address that binds:
a bad one is one clear ValueError instead of a hang.
"""
from __future__ import annotations

import errno
import socket
from typing import Any

from .spec import shown

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
PORT_TRIES = 100
"""a busy port moves to the next one, at most this many times (as viser does)"""


def check_port(port: Any) -> int:
    """A port number 0..65535 (0: any free port; numeric text is accepted), else ValueError."""
    try:
        p = int(str(port).strip(), 10) if isinstance(port, str) else port
    except ValueError:
        p = None
    if not isinstance(p, int) or isinstance(p, bool) or not 0 <= p <= 65535:
        raise ValueError(f"port must be a whole number in [0, 65535] (0: any free port), got {shown(port)}")
    return p


def check_host(host: Any) -> list[tuple]:
    """The socket addresses a host name or IP resolves to (ValueError if it is not a name or does not resolve)."""
    if not isinstance(host, str) or not host.strip() or any(c.isspace() for c in host):
        raise ValueError(f"host must be a host name or IP address such as {DEFAULT_HOST}, got {shown(host)}")
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as e:
        raise ValueError(f"host {shown(host)} does not resolve to an address of this machine ({e}); "
                         f"use e.g. {DEFAULT_HOST} (this machine only) or 0.0.0.0 (every interface)") from None
    return list(dict.fromkeys((family, addr[0]) for family, *_, addr in infos))


def _bind_all(addresses: list[tuple], port: int) -> None:
    """Bind (and release) ``port`` on every address, as the server will; raises OSError."""
    for family, ip in addresses:
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as asyncio's server does
            if family == socket.AF_INET6:
                s.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            s.bind((ip, port))


def bindable_port(host: Any, port: Any) -> int:
    """The first port from ``port`` on that every address of ``host`` binds now (ValueError if none)."""
    port, addresses = check_port(port), check_host(host)
    last = port if port == 0 else min(port + PORT_TRIES - 1, 65535)
    for p in range(port, last + 1):
        try:
            _bind_all(addresses, p)
            return p
        except OSError as e:
            if e.errno != errno.EADDRINUSE:
                raise ValueError(f"cannot listen on {host} port {p}: {e.strerror or e} "
                                 f"(host must be an address of this machine, e.g. {DEFAULT_HOST})") from None
    raise ValueError(f"ports {port}..{last} on {host} are all in use; pass another --port")


def url_of(host: str, port: int) -> str:
    """The URL a browser on this machine opens for a server bound to ``host``."""
    host = {"0.0.0.0": DEFAULT_HOST, "": DEFAULT_HOST, "::": "::1"}.get(host, host)  # every interface: this one
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"
