"""Reading `.rrd` files back for tests: which entities hold data, which views show them, name and properties.

`unshown(path)` is the check every recording test runs: each entity with data in the file must be
shown by some view of the file's own default blueprint, of a class that draws it (a scalar series
in a time-series view, a text log in a text-log view, line strips in a 3D view). Rerun's query
rules are applied as the viewer applies them: `+`/`-` rules, `/**` for a subtree (the path itself
included), `$origin`, the most specific matching rule wins (the last one among equals), and no
other `*` is a wildcard.
"""

from __future__ import annotations

import re
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rerun.blueprint as rrb
from rerun.chunk import RrdReader

PROPERTIES = "/__properties"
#: The reference page whose tables list each recording's entity paths.
RECORDINGS_DOC = Path(__file__).resolve().parent.parent / "docs" / "recordings.md"
#: The view class that draws an entity, by the component that holds its data.
VIEW_CLASS_OF = {"Scalars:scalars": "TimeSeries", "TextLog:text": "TextLog", "LineStrips3D:strips": "3D"}


@dataclass(frozen=True)
class ViewSpec:
    """A view as the viewer sees it: class, origin and content queries."""

    class_identifier: str
    origin: str
    queries: tuple[str, ...]
    name: str = ""


def documented_entity_paths(section: str) -> list[str]:
    """Entity paths listed in docs/recordings.md's table marked `<!-- entity-paths:SECTION -->`."""
    text = RECORDINGS_DOC.read_text()
    marker = f"<!-- entity-paths:{section} -->"
    assert marker in text, f"docs/recordings.md has no table {marker}"
    block = text.split(marker, 1)[1].split("<!-- /entity-paths -->", 1)[0]
    return re.findall(r"^\| `([^`]+)` \|", block, flags=re.M)


def _first(batch: Any, column: str) -> Any:
    value = batch.column(column).to_pylist()[0]
    return value[0] if isinstance(value, list) and len(value) == 1 else value


def rrd_entities(path: str | Path) -> dict[str, set[str]]:
    """Entity paths with (non-static) data, each with the view classes that can draw it (empty: unknown data)."""
    out: dict[str, set[str]] = {}
    for chunk in RrdReader(str(path)).store().stream().to_chunks():
        if chunk.is_static or chunk.entity_path.startswith(PROPERTIES):
            continue
        names = chunk.to_record_batch().schema.names
        out.setdefault(chunk.entity_path, set()).update(VIEW_CLASS_OF[n] for n in names if n in VIEW_CLASS_OF)
    return out


def rrd_views(path: str | Path) -> list[ViewSpec]:
    """The views of the file's blueprint reachable from its viewport (what the viewer lays out)."""
    reader = RrdReader(str(path))
    stores = reader.blueprints()
    assert len(stores) == 1, f"{path}: {len(stores)} blueprints, expected one default blueprint"
    rows: dict[str, dict[str, Any]] = {}
    for chunk in reader.stream(store=stores[0]).to_chunks():
        batch = chunk.to_record_batch()
        row = rows.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            if ":" in name:
                row[name] = _first(batch, name)
    root = rows["/viewport"]["ViewportBlueprint:root_container"]
    stack = [f"container/{uuid.UUID(bytes=bytes(root))}"]
    views = []
    while stack:
        key = "/" + stack.pop()
        if key.startswith("/container/"):
            stack.extend(rows[key]["ContainerBlueprint:contents"])
        else:
            contents = rows.get(key + "/ViewContents", {}).get("ViewContents:query", ["$origin/**"])
            queries = (contents,) if isinstance(contents, str) else tuple(contents)
            row = rows[key]
            views.append(
                ViewSpec(
                    row["ViewBlueprint:class_identifier"],
                    row["ViewBlueprint:space_origin"],
                    queries,
                    row.get("ViewBlueprint:display_name", ""),
                )
            )
    return views


def blueprint_views(blueprint: rrb.Blueprint) -> list[ViewSpec]:
    """The views of a blueprint object, walked from its root container."""
    out = []
    stack: list[Any] = [blueprint.root_container]
    while stack:
        item = stack.pop()
        if isinstance(item, rrb.View):
            contents = item.contents
            queries = (contents,) if isinstance(contents, str) else tuple(str(q) for q in contents)
            out.append(ViewSpec(str(item.class_identifier), str(item.origin), queries, str(item.name or "")))
        else:
            stack.extend(item.contents)
    return out


def _parts(path: str) -> tuple[str, ...]:
    return tuple(p for p in path.split("/") if p)


def view_shows(view: ViewSpec, entity: str) -> bool:
    """Whether `view`'s content queries include `entity` (rerun's rules: see the module docstring)."""
    origin = "/".join(_parts(view.origin))
    target = _parts(entity)
    best: tuple[tuple[int, bool, int], bool] | None = None
    for order, query in enumerate(view.queries):
        q = query.strip()
        include = not q.startswith("-")
        q = q.lstrip("+-").strip().replace("$origin", "/" + origin)
        recursive = q == "**" or q.endswith("/**")
        base = _parts(q[:-2] if recursive else q)
        if target == base or (recursive and target[: len(base)] == base):
            rank = (len(base), not recursive, order)  # longer path, then exact over subtree, then the later rule
            if best is None or rank > best[0]:
                best = (rank, include)
    return best is not None and best[1]


def unshown(path: str | Path, views: list[ViewSpec] | None = None) -> list[str]:
    """Entities with data in `path` that no view (default: the file's own blueprint) of a fitting class shows."""
    views = rrd_views(path) if views is None else views
    missing = []
    for entity, classes in sorted(rrd_entities(path).items()):
        if not any(view_shows(v, entity) and (not classes or v.class_identifier in classes) for v in views):
            missing.append(entity)
    return missing


def recording_name(path: str | Path) -> str | None:
    """The recording's name (`RecordingInfo:name` of its properties), None when it has none."""
    for chunk in RrdReader(str(path)).store().stream().to_chunks():
        if chunk.entity_path == PROPERTIES:
            batch = chunk.to_record_batch()
            if "RecordingInfo:name" in batch.schema.names:
                return _first(batch, "RecordingInfo:name")
    return None


def recording_properties(path: str | Path) -> dict[str, dict[str, Any]]:
    """The recording's properties, `{group: {key: value}}`."""
    out: dict[str, dict[str, Any]] = {}
    for chunk in RrdReader(str(path)).store().stream().to_chunks():
        if chunk.entity_path.startswith(PROPERTIES + "/"):
            batch = chunk.to_record_batch()
            group = out.setdefault(chunk.entity_path[len(PROPERTIES) + 1 :], {})
            group.update({n: _first(batch, n) for n in batch.schema.names if not n.startswith("rerun.")})
    return out


def application_id(path: str | Path) -> str:
    return RrdReader(str(path)).recordings()[0].application_id


def rrd_text_log(path: str | Path, entity: str = "/events") -> list[tuple[float, str, str]]:
    """`(time s, text, level)` of a text-log entity, in time order."""
    out = []
    for chunk in RrdReader(str(path)).store().stream().to_chunks():
        if chunk.entity_path == entity and not chunk.is_static:
            batch = chunk.to_record_batch()
            times = batch.column("sim_time").cast("int64").to_pylist()
            texts = [v[0] for v in batch.column("TextLog:text").to_pylist()]
            levels = [v[0] for v in batch.column("TextLog:level").to_pylist()]
            out += [(t * 1e-9, x, lv) for t, x, lv in zip(times, texts, levels, strict=True)]
    return sorted(out)


def rrd_scalars(path: str | Path, entity: str) -> tuple[list[float], list[float]]:
    """Times (s) and values of a scalar series."""
    t: list[float] = []
    v: list[float] = []
    for chunk in RrdReader(str(path)).store().stream().to_chunks():
        if chunk.entity_path == entity and not chunk.is_static:
            batch = chunk.to_record_batch()
            t += [x * 1e-9 for x in batch.column("sim_time").cast("int64").to_pylist()]
            v += [x[0] for x in batch.column("Scalars:scalars").to_pylist()]
    order = sorted(range(len(t)), key=t.__getitem__)
    return [t[i] for i in order], [v[i] for i in order]


def rrd_rows(path: Path) -> dict[str, int]:
    """Non-static rows per entity path in an .rrd file."""
    rows: dict[str, int] = {}
    for chunk in RrdReader(str(path)).store().stream().to_chunks():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows
