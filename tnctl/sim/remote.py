"""A plant in another process (docs/remote.md): what its server (`tnctl.sim.plant_server`) and its client
(`tnctl.sim.plant_client.RemotePlant`) share: addresses, the mechanism handshake, reading a line, closing a link.

The wire format itself is `tnctl.sim.protocol`.
"""

from __future__ import annotations

import math
import socket
import time
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from tnctl.sim.errors import ConfigError
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.protocol import (
    MAX_LINE,
    ProtocolError,
)

SAFE_ACTIONS = ("zero", "hold")
DEFAULT_HOST = "127.0.0.1"
#: How long either side waits for the other's hello, s.
HANDSHAKE_TIMEOUT = 5.0


def parse_url(url: str) -> tuple[str, int]:
    """`tcp://HOST:PORT` as `(host, port)`, or a one-line `ConfigError`."""
    parts = urlsplit(url)
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme != "tcp" or not parts.hostname or port is None or parts.path not in ("", "/"):
        raise ConfigError(f"plant address {url!r}: expected tcp://HOST:PORT, e.g. tcp://127.0.0.1:5600")
    return parts.hostname, port


def _limits(values: np.ndarray) -> list[float | None]:
    """Torque limits as JSON holds them: None where infinite (no limit)."""
    return [float(v) if math.isfinite(v) else None for v in values]


def mechanism_hello(mech: Mechanism) -> dict[str, Any]:
    """What identifies a mechanism on the wire: its name, joints (with units) and actuators (with limits)."""
    return {
        "mechanism": mech.name,
        "joints": list(mech.joint_names),
        "position_units": list(mech.position_units),
        "actuators": list(mech.actuator_names),
        "torque_min": _limits(mech.torque_min),
        "torque_max": _limits(mech.torque_max),
    }


def mechanism_mismatch(ours: dict[str, Any], theirs: dict[str, Any]) -> str | None:
    """What differs between two `mechanism_hello`s (None: they are the same mechanism)."""
    for key in ("mechanism", "joints", "actuators", "torque_min", "torque_max"):
        if ours.get(key) != theirs.get(key):
            return f"{key} {theirs.get(key)!r} where the plant has {ours.get(key)!r}"
    return None


def read_line(sock: socket.socket, timeout: float, who: str) -> tuple[bytes, bytes]:
    """One newline-terminated line (at most `MAX_LINE` bytes) within `timeout` s, else `ProtocolError`; returns it and
    the bytes that came after it (the peer's first frames may share a segment with its hello)."""
    end = time.monotonic() + timeout
    buf = bytearray()
    while b"\n" not in buf:
        left = end - time.monotonic()
        if left <= 0:
            raise ProtocolError(f"{who} sent no complete hello line within {timeout:g} s")
        sock.settimeout(left)
        try:
            chunk = sock.recv(4096)
        except TimeoutError:
            continue
        if not chunk:
            raise ProtocolError(f"{who} closed the connection during the handshake")
        buf += chunk
        if len(buf) > MAX_LINE and b"\n" not in buf[:MAX_LINE]:
            raise ProtocolError(f"{who} sent a hello line longer than {MAX_LINE} bytes")
    at = buf.index(b"\n")
    return bytes(buf[:at]), bytes(buf[at + 1 :])


def close_link(conn: socket.socket, linger: float = 0.5) -> None:
    """Close our side after the summary and read what the client still sends (a command that crossed the final
    observation), for at most `linger` s, until it closes: a socket closed with unread data sends a reset, which
    may make the client's system drop the final observation and summary before it reads them."""
    conn.shutdown(socket.SHUT_WR)
    end = time.monotonic() + linger
    while (left := end - time.monotonic()) > 0:
        conn.settimeout(left)
        if not conn.recv(65536):
            return
