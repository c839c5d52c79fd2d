"""UDP sockets as every process opens them: bound, non-blocking, with a clear error
when the port cannot be had; and the checks of an address a process is told to bind."""

from __future__ import annotations

import errno
import ipaddress
import socket

from vehicle_sim.base.errors import ConfigError

MAX_DATAGRAM = 2048  # bytes read per datagram: more than any MAVLink 2 frame (280)
LOOPBACK = "127.0.0.1"  # every process's default address: one host, nothing reachable from outside


def ip_address(text: str, what: str) -> str:
    """`text` if it is an IPv4 address (a host name is refused: say which address)."""
    try:
        return str(ipaddress.IPv4Address(text))
    except ValueError:
        raise ConfigError(f"{what}: {text!r} is not an IPv4 address") from None


def is_loopback(host: str) -> bool:
    """True for an address that only this host can reach (127.0.0.0/8)."""
    return ipaddress.IPv4Address(host).is_loopback


def check_local_address(host: str, what: str) -> None:
    """A ConfigError unless `host` is an IPv4 address of this host (one that a socket
    can be bound to here)."""
    ip_address(host, what)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.bind((host, 0))
        except OSError as exc:
            if exc.errno == errno.EADDRNOTAVAIL:
                raise ConfigError(f"{what}: {host} is not an address of this host") from None
            raise ConfigError(f"{what}: cannot bind {host}: {exc.strerror}") from None


def bind_udp(host: str, port: int, what: str) -> socket.socket:
    """A non-blocking UDP socket bound to (host, port), or a ConfigError saying why not."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise ConfigError(f"UDP port {host}:{port} for {what} is already in use") from None
        raise ConfigError(f"cannot bind UDP {host}:{port} for {what}: {exc.strerror}") from None
    sock.setblocking(False)
    return sock
