"""UDP sockets as every process opens them: bound, non-blocking, with a clear error
when the port cannot be had."""

from __future__ import annotations

import errno
import socket

from vehicle_sim.base.errors import ConfigError

MAX_DATAGRAM = 2048  # bytes read per datagram: more than any MAVLink 2 frame (280)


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
