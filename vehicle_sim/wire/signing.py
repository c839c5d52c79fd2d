"""MAVLink 2 signing of the ground-station links: the key file, and the signing state
of one link (what it sends is signed, what it receives is checked).

The key file holds a passphrase on one line (printable ASCII, no spaces, at least
MIN_PASSPHRASE characters); the 32-byte secret key is its SHA-256, as MAVProxy's
`signing setup PASSPHRASE` and `signing key PASSPHRASE` derive it. `generate_key_file`
writes 64 random hex digits (256 bits), mode 0600.

Outgoing packets are signed by pymavlink (`codec.signing`), with a timestamp kept at
least at the wall clock (10 µs units since 2015-01-01) by `refresh()`, as MAVProxy
does. Incoming packets are checked by `check()` the way the MAVLink C library
(ArduPilot's) does: the signature first, then the timestamp, which must be newer than
the last one of its stream (link id, system, component) or, for a stream not seen
yet, at most a minute older than ours. pymavlink's own check records the timestamp
before it verifies the signature, so a single packet with a wrong key and a far
future timestamp would lock the real ground station out; it is not used.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import secrets
import time
from pathlib import Path

from vehicle_sim.base.errors import ConfigError
from vehicle_sim.base.udp import is_loopback
from vehicle_sim.wire.sitl_protocol import mavlink

MIN_PASSPHRASE = 8
EPOCH_2015_S = 1420070400  # the signing timestamps' epoch, 2015-01-01T00:00:00Z
ONE_MINUTE = 60 * 100_000  # in timestamp units (10 µs)

# Refusal reasons, as counted in the links' stats.
UNSIGNED = "signing: unsigned message"
BAD_SIGNATURE = "signing: bad signature"
REPLAY = "signing: replayed message"
OLD_TIMESTAMP = "signing: new stream over a minute old"


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte secret key of a passphrase (MAVProxy's convention)."""
    return hashlib.sha256(passphrase.encode("ascii")).digest()


def read_key_file(path: Path) -> bytes:
    """The secret key of the passphrase in `path`; ConfigError if it has none."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read signing key file {path}: {exc.strerror}") from None
    try:
        text = raw.decode("ascii").strip()
    except UnicodeDecodeError:
        raise ConfigError(f"signing key file {path}: not ASCII") from None
    if any(not ("!" <= ch <= "~") for ch in text):
        raise ConfigError(f"signing key file {path}: one passphrase without spaces expected")
    if len(text) < MIN_PASSPHRASE:
        raise ConfigError(
            f"signing key file {path}: passphrase of {len(text)} characters, "
            f"at least {MIN_PASSPHRASE} expected"
        )
    return key_from_passphrase(text)


def generate_key_file(path: Path) -> None:
    """Write a new random passphrase to `path` (mode 0600); never overwrites a file."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise ConfigError(f"signing key file {path} exists (use it with --signing-key)") from None
    except OSError as exc:
        raise ConfigError(f"cannot write signing key file {path}: {exc.strerror}") from None
    with os.fdopen(fd, "w", encoding="ascii") as f:
        os.fchmod(fd, 0o600)  # whatever the umask
        f.write(secrets.token_hex(32) + "\n")


def require_signing(host: str, signed: bool, insecure: bool, what: str, flag: str) -> None:
    """A ground-station link bound to `host` beyond loopback must be signed: a ConfigError
    unless it is, or the user asked for it unsigned with `flag` (then a warning)."""
    if is_loopback(host) or signed:
        return
    if not insecure:
        raise ConfigError(
            f"{what} on {host} is reachable from other hosts: sign it (--signing-key FILE) "
            f"or pass {flag} to run it unsigned"
        )
    logging.getLogger("asv-signing").warning(
        "%s on %s is UNSIGNED and reachable from other hosts (%s): anyone on the network "
        "can command the vessels",
        what,
        host,
        flag,
    )


def signing_timestamp() -> int:
    """Now, in signing timestamp units (10 µs since 2015-01-01)."""
    return int((max(time.time(), EPOCH_2015_S) - EPOCH_2015_S) * 100_000)


class LinkSigning:
    """The signing state of one link: its codec signs, `check` judges what arrives."""

    def __init__(self, key: bytes, codec: mavlink.MAVLink) -> None:
        self.key = key  # 32 bytes (read_key_file)
        self.state = codec.signing
        self.state.secret_key = key
        self.state.sign_outgoing = True
        self.state.timestamp = signing_timestamp()

    def refresh(self) -> None:
        """Keep the outgoing timestamp at least at the wall clock (an idle link does not
        fall a minute behind and get its packets refused as old)."""
        self.state.timestamp = max(self.state.timestamp, signing_timestamp())

    def check(self, msg: mavlink.MAVLink_message) -> str | None:
        """None if `msg` is correctly signed and new, else the reason to refuse it."""
        buf = bytes(msg.get_msgbuf())
        signed = buf[0] == mavlink.PROTOCOL_MARKER_V2 and buf[2] & mavlink.MAVLINK_IFLAG_SIGNED
        if not signed:  # (a signed frame has its 13-byte trailer: pymavlink checked the length)
            return UNSIGNED
        digest = hashlib.sha256(self.key + buf[:-6]).digest()[:6]
        if not hmac.compare_digest(digest, buf[-6:]):
            return BAD_SIGNATURE
        timestamp = int.from_bytes(buf[-12:-6], "little")
        stream = (buf[-13], msg.get_srcSystem(), msg.get_srcComponent())
        last = self.state.stream_timestamps.get(stream)
        if last is not None and timestamp <= last:
            return REPLAY
        if last is None and timestamp + ONE_MINUTE < self.state.timestamp:
            return OLD_TIMESTAMP
        self.state.stream_timestamps[stream] = timestamp
        self.state.timestamp = max(self.state.timestamp, timestamp)
        return None
