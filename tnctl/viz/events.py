"""What happened in an episode, as markers: the episode's own events and the outcome its metrics report.

Shared by the recordings (text-log lines with a level) and the figures (vertical markers). Kinds:
"switch" (the plant changed), "release" (the controller was switched off), "diverged", "settled"
(from the metrics' `settle_time_s`), "success" / "failed" (from `success` and, when present,
`failure_reason`). Nothing here recomputes the metrics.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

#: Text-log levels of the event kinds (the viewer colours and filters by level).
EVENT_LEVELS = {"switch": "WARN", "release": "WARN", "diverged": "ERROR", "settled": "INFO", "success": "INFO", "failed": "ERROR"}


def event_kind(text: str) -> str:
    """The kind of an episode event from its description: "switch", "release", "diverged" or "event"."""
    low = text.lower()
    for kind, word in (("diverged", "diverged"), ("switch", "switched"), ("release", "released")):
        if word in low:
            return kind
    return "event"


def episode_events(events: Iterable[tuple[float, str]] | Iterable[Mapping[str, Any]]) -> list[tuple[float, str, str]]:
    """`(time, "kind: description", level)` of an episode's own events (switches, release, divergence).

    Args:
        events: `Episode.events` (`(time, description)` pairs) or the `events` list of a metrics dict
            (`{"time": .., "event": ..}`).
    """
    out = []
    for item in events:
        t, text = (item["time"], item["event"]) if isinstance(item, Mapping) else item
        kind = event_kind(text)
        label = text if kind == "event" or text.lower().startswith(kind) else f"{kind}: {text}"
        out.append((float(t), label, EVENT_LEVELS.get(kind, "INFO")))
    return out


def outcome_events(metrics: Mapping[str, Any], end_time: float) -> list[tuple[float, str, str]]:
    """The "settled" event at `settle_time_s` and "success" / "failed: <reason>" at the end, read from a metrics dict."""
    out = []
    settle = metrics.get("settle_time_s")
    if settle is not None:
        out.append((float(settle), f"settled: within tolerance from {float(settle):.2f} s on", EVENT_LEVELS["settled"]))
    if "success" in metrics:
        if metrics["success"]:
            out.append((float(end_time), "success", EVENT_LEVELS["success"]))
        else:
            reason = metrics.get("failure_reason") or (f"episode {metrics['status']}" if metrics.get("status", "ok") != "ok" else "")
            out.append((float(end_time), f"failed: {reason}" if reason else "failed", EVENT_LEVELS["failed"]))
    return out
