"""The plant protocol (version 1): how a controller drives a plant in another process over TCP (docs/remote.md).

A session is one episode. The client (the controller) connects and sends its hello, one line of JSON; the
server (the plant) answers with one line of JSON, accepting (the mechanism, its joints and actuators, the
period and the torque limits) or refusing (an `error`). Then, every control period k, the server sends an
`Observation` and the client answers with a `Command` for the same k, both fixed-size binary frames:

    observation  "TNo1" | k u32 | status u8 | 3 pad | time f64 | y (n f64) | x (2n f64) | applied (m f64) | crc32 u32
                 status: 0 running, 1 end, 2 diverged, 3 aborted
    command      "TNc1" | k u32 | u (m f64) | crc32 u32

little-endian; the CRC-32 covers every byte before it. `y` are the measured positions, `x` the true state
(NaN where the plant has none, e.g. hardware), `applied` the torque the plant's side passed to the actuators
over the period before (the command clipped to the limits, or the safe action; before any simulated torque noise).
The last observation has status `END`, `DIVERGED` or `ABORTED` (the server ended the session early: the
client stalled) and wants no command; then the server sends its session summary, one line of JSON, and closes.

This module is the wire format only: encoding, decoding, and `CommandParser`, which finds the commands in
whatever bytes arrive (fragments, garbage, corrupted frames) and never raises on them.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

PROTOCOL = "tnctl-plant"
VERSION = 1
OBS_MAGIC = b"TNo1"
CMD_MAGIC = b"TNc1"
#: Observation status codes. ABORTED: the server ended the session early (the client stalled, or the server was
#: stopped); the summary follows.
RUNNING, END, DIVERGED, ABORTED = 0, 1, 2, 3
STATUS_NAMES = {RUNNING: "running", END: "end", DIVERGED: "diverged", ABORTED: "aborted"}
#: The longest hello line either side reads, bytes: a hello is a few hundred.
MAX_LINE = 65536
#: How many unparsed bytes `CommandParser` keeps: a client that floods the server cannot grow its memory.
MAX_BUFFER = 65536

_OBS_HEAD = struct.Struct("<4sIB3xd")
_CMD_HEAD = struct.Struct("<4sI")
_CRC = struct.Struct("<I")


class ProtocolError(Exception):
    """A peer broke the protocol (a refused or malformed hello, a bad frame from the server)."""


def obs_size(n: int, m: int) -> int:
    """Bytes of an observation frame for `n` joints and `m` actuators."""
    return _OBS_HEAD.size + 8 * (3 * n + m) + _CRC.size


def cmd_size(m: int) -> int:
    """Bytes of a command frame for `m` actuators."""
    return _CMD_HEAD.size + 8 * m + _CRC.size


def _seal(body: bytes) -> bytes:
    return body + _CRC.pack(zlib.crc32(body))


def encode_observation(k: int, status: int, t: float, y: np.ndarray, x: np.ndarray, applied: np.ndarray) -> bytes:
    """One observation frame: step `k`, `status`, time `t` s, positions `y` `(n,)`, state `x` `(2n,)`, torque `applied` `(m,)`."""
    values = np.concatenate([np.asarray(y, "<f8"), np.asarray(x, "<f8"), np.asarray(applied, "<f8")]).astype("<f8")
    return _seal(_OBS_HEAD.pack(OBS_MAGIC, k, status, t) + values.tobytes())


def encode_command(k: int, u: np.ndarray) -> bytes:
    """One command frame: the torque `u` `(m,)` for step `k`."""
    return _seal(_CMD_HEAD.pack(CMD_MAGIC, k) + np.asarray(u, "<f8").tobytes())


@dataclass(frozen=True)
class Observation:
    step: int
    status: int
    time: float
    y: np.ndarray
    x: np.ndarray
    applied: np.ndarray


def decode_observation(frame: bytes, n: int, m: int) -> Observation:
    """The observation in `frame` (exactly `obs_size(n, m)` bytes).

    Raises:
        ProtocolError: wrong size, magic, checksum or status.
    """
    if len(frame) != obs_size(n, m):
        raise ProtocolError(f"observation of {len(frame)} bytes, expected {obs_size(n, m)}")
    if zlib.crc32(frame[: -_CRC.size]) != _CRC.unpack_from(frame, len(frame) - _CRC.size)[0]:
        raise ProtocolError("observation with a bad checksum")
    magic, k, status, t = _OBS_HEAD.unpack_from(frame)
    if magic != OBS_MAGIC or status not in STATUS_NAMES:
        raise ProtocolError(f"not an observation frame (magic {magic!r}, status {status})")
    v = np.frombuffer(frame, "<f8", 3 * n + m, _OBS_HEAD.size).astype(float)
    return Observation(step=k, status=status, time=t, y=v[:n], x=v[n : 3 * n], applied=v[3 * n :])


@dataclass
class CommandParser:
    """Commands out of a byte stream that may hold anything: `feed` bytes as they arrive, get the valid commands.

    A valid command is `cmd_size(m)` bytes starting with the magic whose checksum holds. Bytes before a
    magic, and a frame whose checksum fails (its first byte is dropped and the search goes on), are counted
    and skipped, so the parser finds the next good frame after any garbage. Torques are returned as sent
    (they may be NaN or huge): what to apply is the server's decision.

    Attributes:
        m: actuators per command.
        garbage_bytes: bytes skipped (not part of a valid frame, or dropped when the buffer overflowed).
        bad_frames: frames that began with the magic but failed the checksum.
    """

    m: int
    garbage_bytes: int = 0
    bad_frames: int = 0
    _buf: bytearray = field(default_factory=bytearray, repr=False)

    def feed(self, data: bytes) -> list[tuple[int, np.ndarray]]:
        """Add `data`; returns the complete valid commands found, `(step, torque (m,))`, in stream order."""
        self._buf += data
        if len(self._buf) > MAX_BUFFER:
            drop = len(self._buf) - MAX_BUFFER
            del self._buf[:drop]
            self.garbage_bytes += drop
        size = cmd_size(self.m)
        out: list[tuple[int, np.ndarray]] = []
        while True:
            at = self._buf.find(CMD_MAGIC)
            if at < 0:  # keep a tail that may be the start of a magic
                keep = min(len(self._buf), len(CMD_MAGIC) - 1)
                self.garbage_bytes += len(self._buf) - keep
                del self._buf[: len(self._buf) - keep]
                return out
            self.garbage_bytes += at
            del self._buf[:at]
            if len(self._buf) < size:
                return out
            frame = bytes(self._buf[:size])
            if zlib.crc32(frame[: -_CRC.size]) != _CRC.unpack_from(frame, size - _CRC.size)[0]:
                self.bad_frames += 1
                self.garbage_bytes += 1
                del self._buf[:1]
                continue
            del self._buf[:size]
            k = _CMD_HEAD.unpack_from(frame)[1]
            out.append((k, np.frombuffer(frame, "<f8", self.m, _CMD_HEAD.size).astype(float)))


def hello_line(message: dict[str, Any]) -> bytes:
    """A hello (either side's) as the line sent: compact JSON, newline-terminated."""
    return (json.dumps({"protocol": PROTOCOL, "version": VERSION, **message}, allow_nan=False) + "\n").encode()


def parse_hello(line: bytes, who: str) -> dict[str, Any]:
    """A received hello line as a dict, its protocol and version checked.

    Raises:
        ProtocolError: not one JSON object, another protocol, another version (the message names both).
    """
    try:
        msg = json.loads(line.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as err:
        raise ProtocolError(f"{who} sent no JSON hello ({err})") from None
    if not isinstance(msg, dict) or msg.get("protocol") != PROTOCOL:
        raise ProtocolError(f"{who} does not speak {PROTOCOL} (got {str(msg)[:80]!r})")
    if msg.get("version") != VERSION:
        raise ProtocolError(f"{who} speaks {PROTOCOL} version {msg.get('version')!r}; this tnctl speaks version {VERSION}")
    return msg
