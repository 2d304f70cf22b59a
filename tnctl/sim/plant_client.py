"""The plant client: `RemotePlant`, which a controller steps as if the plant served over TCP were its own
(`tnctl control --plant`, docs/remote.md).
"""

from __future__ import annotations

import contextlib
import json
import select
import socket
import time
from typing import Any

import numpy as np

from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.errors import ConfigError
from tnctl.sim.model import PlantModel
from tnctl.sim.plant import DIVERGED, OK
from tnctl.sim.protocol import (
    ABORTED,
    RUNNING,
    Observation,
    ProtocolError,
    decode_observation,
    encode_command,
    hello_line,
    obs_size,
    parse_hello,
)
from tnctl.sim.protocol import DIVERGED as OBS_DIVERGED
from tnctl.sim.remote import HANDSHAKE_TIMEOUT, mechanism_hello, mechanism_mismatch, parse_url, read_line

# -- the client ----------------------------------------------------------------------------------------------
#: How long a client keeps trying a refused connection, s: a server started a moment before is still loading.
CONNECT_PATIENCE = 5.0


def _connect(host: str, port: int, url: str) -> socket.socket:
    """A connection to the server, retried while it is refused for up to `CONNECT_PATIENCE` s; else one-line `ConfigError`."""
    end = time.monotonic() + CONNECT_PATIENCE
    while True:
        try:
            return socket.create_connection((host, port), timeout=HANDSHAKE_TIMEOUT)
        except ConnectionRefusedError as err:
            if time.monotonic() > end:
                raise ConfigError(f"cannot reach the plant at {url}: {err.strerror or err} (for {CONNECT_PATIENCE:g} s)") from None
            time.sleep(0.1)
        except OSError as err:
            raise ConfigError(f"cannot reach the plant at {url}: {err.strerror or err}") from None


class RemotePlant:
    """A plant served at `url`, stepped like a `tnctl.sim.plant.Plant` by `run_episode` (the episode's length and start
    are the server's; the client asks for `duration`). `step` returns the torque the plant's side passed to the
    actuators (the command clipped, or the safe action), which `run_episode` tells the controller
    (`reports_actuation`): an estimator then predicts with the torque the plant got, not the one it asked for.

    A client that fell behind answers the newest observation only: `run_episode` asks `stale()` before each step
    and `skip()`s an observation a newer one follows (counted in `skipped`). The session ends normally with the
    final observation (end or diverged), whatever happened to a command sent after the server moved on.

    Args:
        url: `tcp://HOST:PORT` of a `tnctl plant serve`.
        plant_model: the controller's own model of the plant: its mechanism must be the server's (checked at the
            handshake, both ways) and it draws the recording.
        duration: the episode to ask for, s.
        timeout: how long to wait for any message from the server, s.
    Raises:
        ConfigError: the server cannot be reached, speaks another protocol version, or serves another mechanism.
    """

    def __init__(self, url: str, plant_model: PlantModel, duration: float, timeout: float = 2.0) -> None:
        host, port = parse_url(url)
        self.url, self.plant_model, self.model = url, plant_model, plant_model.model
        self.mechanism = mech = plant_model.mechanism
        self.timeout = timeout
        self.sock = _connect(host, port, url)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            self.sock.sendall(hello_line({**mechanism_hello(mech), "duration": float(duration)}))
            line, early = read_line(self.sock, HANDSHAKE_TIMEOUT, f"the plant at {url}")
            reply = parse_hello(line, f"the plant at {url}")
        except (OSError, ProtocolError) as err:
            self.sock.close()
            raise ConfigError(f"handshake with the plant at {url} failed: {err}") from None
        if not reply.get("ok"):
            self.sock.close()
            raise ConfigError(f"the plant at {url} refused: {reply.get('error', 'no reason given')}")
        problem = mechanism_mismatch(mechanism_hello(mech), reply)
        if problem is not None:
            self.sock.close()
            raise ConfigError(f"the plant at {url} serves another mechanism: {problem}")
        if reply.get("period") != CONTROL_PERIOD:
            self.sock.close()
            raise ConfigError(f"the plant at {url} runs a period of {reply.get('period')!r} s; tnctl control needs {CONTROL_PERIOD:g} s")
        self.hello = reply
        self.dt = CONTROL_PERIOD
        self._lo, self._hi = mech.torque_min, mech.torque_max
        self._size = obs_size(mech.n, mech.m)
        self._buf = bytearray(early)  # the first observation may have come with the reply
        self.status, self.divergence, self.state_lost = OK, "", False
        self.steps = 0
        self.reports_actuation = True
        self.summary: dict[str, Any] | None = None
        self._obs: Observation | None = None
        self._closed = False
        self._send_error: OSError | None = None  # a command that could not be sent (the server may have ended already)
        self.skipped = 0  # observations left unanswered because a newer one was waiting (`stale`)
        #: whether observations carry the true state (else NaN, as from hardware: the run is judged on the estimate)
        self.reports_true_state = bool(reply.get("true_state"))

    # What `run_episode` reads of a plant.
    @property
    def state(self) -> np.ndarray:
        assert self._obs is not None, "reset first"
        return self._obs.x.copy()

    @property
    def time(self) -> float:
        return self.steps * self.dt

    def measure(self) -> np.ndarray:
        assert self._obs is not None, "reset first"
        return self._obs.y.copy()

    def saturate(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self._lo, self._hi)

    def reset(self, x0: np.ndarray) -> np.ndarray:
        """The first observation (the plant starts where the server put it; `x0` is the server's `--init`)."""
        self._receive(0)
        return self.measure()

    def step(self, u: np.ndarray) -> np.ndarray:
        """Send the torque for this step; returns the torque the plant's side passed on for it (from the next observation)."""
        try:
            self.sock.sendall(encode_command(self.steps, np.asarray(u, float)))
        except OSError as err:
            # The server may have ended the session while this step was computed (its final observation and
            # summary are then already here, and the command was merely late): only a missing observation is a failure.
            self._send_error = err
        return self._advance()

    def stale(self) -> bool:
        """Whether a newer observation than the current one is already waiting (read without blocking): the client
        fell behind, and answering the current one would be late (docs/remote.md: answer the newest)."""
        if self._obs is None or self._obs.status != RUNNING:
            return False
        if len(self._buf) < self._size:
            with contextlib.suppress(OSError):  # a connection gone is reported when an observation is missing
                while select.select([self.sock], [], [], 0)[0]:
                    chunk = self.sock.recv(65536)
                    if not chunk:
                        break
                    self._buf += chunk
        return len(self._buf) >= self._size

    def skip(self) -> np.ndarray:
        """Leave the current observation unanswered (`stale`); returns the torque the plant passed on for its step."""
        self.skipped += 1
        return self._advance()

    def _advance(self) -> np.ndarray:
        self.steps += 1
        obs = self._receive(self.steps)
        if obs.status == OBS_DIVERGED:
            self.status, self.divergence = DIVERGED, "the plant reported divergence"
        return obs.applied.copy()

    def switch(self, spec: object) -> None:
        raise ConfigError("a served plant's switches are the server's (tnctl plant serve)")

    def _aborted(self, obs: Observation) -> ConfigError:
        """The server ended the session early: its reason, from the summary that follows."""
        self._obs = obs
        summary = self.close()
        why = summary["outcome"] if summary else "no reason given"
        return ConfigError(f"the plant at {self.url} ended the session at step {obs.step}: {why}")

    def _gone(self, k: int, err: OSError | None) -> ConfigError:
        """The connection ended (`err`: with an error) before observation `k`, which a normal end sends first."""
        if err is not None:
            return ConfigError(f"the plant at {self.url} went away at step {k}: {err.strerror or err}")
        if self._send_error is not None:  # the command for the step before could not go out either
            return ConfigError(f"the plant at {self.url} went away at step {k - 1}: {self._send_error.strerror or self._send_error}")
        return ConfigError(f"the plant at {self.url} closed the connection at step {k}")

    def _receive(self, k: int) -> Observation:
        end = time.monotonic() + self.timeout
        while len(self._buf) < self._size:
            left = end - time.monotonic()
            if left <= 0:
                raise ConfigError(f"the plant at {self.url} sent no observation for {self.timeout:g} s (step {k})")
            self.sock.settimeout(left)
            try:
                chunk = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError as err:
                raise self._gone(k, err) from None
            if not chunk:
                raise self._gone(k, None)
            self._buf += chunk
        frame = bytes(self._buf[: self._size])
        del self._buf[: self._size]
        try:
            obs = decode_observation(frame, self.mechanism.n, self.mechanism.m)
        except ProtocolError as err:
            raise ConfigError(f"the plant at {self.url} sent a bad frame at step {k}: {err}") from None
        if obs.status == ABORTED:
            raise self._aborted(obs)
        if obs.step != k:
            raise ConfigError(f"the plant at {self.url} sent the observation of step {obs.step} when step {k} was due")
        self._obs = obs
        return obs

    def close(self) -> dict[str, Any] | None:
        """Read the server's session summary (after the last observation) and close; returns it (None if none came)."""
        if self._closed:
            return self.summary
        self._closed = True
        try:
            if self._obs is not None and self._obs.status != RUNNING:
                end = time.monotonic() + self.timeout
                while b"\n" not in self._buf and time.monotonic() < end:
                    self.sock.settimeout(max(end - time.monotonic(), 1e-3))
                    try:
                        chunk = self.sock.recv(65536)
                    except TimeoutError:
                        continue
                    if not chunk:
                        break
                    self._buf += chunk
                if b"\n" in self._buf:
                    with contextlib.suppress(OSError):
                        self.summary = json.loads(bytes(self._buf[: self._buf.index(b"\n")]).decode())
        except (OSError, ValueError):
            self.summary = None
        finally:
            self.sock.close()
        return self.summary
