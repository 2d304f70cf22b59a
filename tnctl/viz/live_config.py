"""What a live view is (`LiveConfig`) and where its viewer is (`viewer_address`, `viewer_listening`): the part of live
viewing (`tnctl.viz.live`) that needs no rerun, so that checking a command's flags does not import it."""

from __future__ import annotations

import socket
import urllib.parse
from dataclasses import dataclass

from tnctl.sim.errors import ConfigError

MODES = ("connect", "serve", "spawn")
#: rerun's own default (`RecordingStream.connect_grpc`, `rerun --connect`).
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
#: How long a TCP connect to the viewer may take before the run counts it absent, s (a local viewer answers in
#: well under a millisecond; rerun's gRPC client would otherwise buffer silently for one that is not there).
PROBE_TIMEOUT = 0.5
_SCHEMES = {"rerun": 443, "rerun+https": 443, "rerun+http": 80}


def viewer_address(url: str) -> tuple[str, int]:
    """`(host, port)` of a rerun gRPC URL (`rerun+http://HOST:PORT/proxy`), as `connect_grpc` takes it; one line if malformed."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme not in _SCHEMES or not parts.hostname:
        raise ConfigError(f"viewer URL {url!r}: expected rerun+http://HOST:PORT/proxy (schemes: {', '.join(_SCHEMES)})")
    try:
        port = parts.port
    except ValueError:
        raise ConfigError(f"viewer URL {url!r}: the port is not a number in 0-65535") from None
    if parts.path.rstrip("/") != "/proxy":
        raise ConfigError(f"viewer URL {url!r}: the path must be /proxy, as rerun's viewers serve it")
    return parts.hostname, port if port is not None else _SCHEMES[parts.scheme]


def viewer_listening(url: str, timeout: float = PROBE_TIMEOUT) -> bool:
    """Whether something accepts a TCP connection at the URL's host and port within `timeout` s."""
    host, port = viewer_address(url)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


@dataclass(frozen=True)
class LiveConfig:
    """Where and how often a run streams live.

    Attributes:
        mode: "connect" (to `url`), "serve" (a gRPC server of this process and a web viewer) or "spawn"
            (start a native viewer and connect to it).
        url: the viewer's gRPC URL for "connect" (None: rerun's default `DEFAULT_URL`).
        every: control steps per batch sent (10: every 100 ms of simulated time).
        flush_timeout: s the end of the run waits for the viewer to take what is left, at most.
    """

    mode: str = "connect"
    url: str | None = None
    every: int = 10
    flush_timeout: float = 2.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"LiveConfig.mode {self.mode!r}: valid: {', '.join(MODES)}")
        if not (isinstance(self.every, int) and self.every >= 1):
            raise ConfigError(f"LiveConfig.every must be an integer >= 1 (control steps per batch), got {self.every!r}")
        if not self.flush_timeout >= 0:
            raise ConfigError(f"LiveConfig.flush_timeout must be >= 0 s, got {self.flush_timeout}")
        if self.url is not None:
            if self.mode != "connect":
                raise ConfigError(f"LiveConfig.url names a viewer to connect to; LiveConfig.mode {self.mode!r} starts its own")
            viewer_address(self.url)

    @property
    def target(self) -> str:
        return self.url or DEFAULT_URL
