"""Sweeps: grids or random samples of closed-loop episodes, one CSV row each, resumable, local or Ray.

A *setting* is a flat dict naming one episode: `mechanism`, `controller`, `estimator`, `params`,
`duration`, `seed`, `meas_noise`, `torque_noise`, `delay`, `init.FIELD` and `target.JOINT` (FIELD
any name of a state entry the mechanism accepts: `init.theta1`, `init.shoulder`, `init.elbow.vel`,
...; unnamed entries keep the mechanism's start, the target's are 0), and any number of overrides
`set:KIND/NAME/ATTR` (the value goes into a `--set`: plant and controller both see it) and
`plant:KIND/NAME/ATTR` (a `--plant-set`: the plant alone, from the first step; controllers are
designed without it), and `scale:KIND/NAME/ATTR` (the plant alone as well, the value a factor on that physical
quantity's value in the design plant: `tnctl.sim.scaling`). A sweep is the product of
its axes (or a random sample of it) on top of fixed defaults. Each setting has an `episode_id`
(a hash of the setting), so a rerun skips every row already in the table: rows are appended one
whole line at a time (one `write` on an `O_APPEND` descriptor, then fsync), and a torn last line
left by a kill is dropped on resume.

The episode function maps a setting to a dict of metrics; the table's metric columns are given with it (a nested
dict of metrics becomes one column per key: `final_error.elbow`). Backends only decide where it runs
(`tnctl.experiments.sweep_backends`: a local process pool, the default, or Ray tasks); closed-loop episodes as
settings are `tnctl.experiments.sweep_control`.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import io
import itertools
import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tnctl.experiments.sweep_backends import EpisodeFn, run_local, run_ray
from tnctl.sim.errors import ConfigError
from tnctl.threads import on_one_thread

#: Scalar setting fields a sweep may vary, with their types.
FIELDS: dict[str, type] = {
    "mechanism": str,
    "task": str,
    "controller": str,
    "estimator": str,
    "params": str,
    "duration": float,
    "seed": int,
    "meas_noise": float,
    "torque_noise": float,
    "delay": float,
}
#: Prefixes of the state axes (floats): any of the mechanism's field names follows (`init.elbow.vel`, `target.theta1`).
STATE_PREFIXES = ("init.", "target.")
SET_PREFIX = "set:"
PLANT_PREFIX = "plant:"
SCALE_PREFIX = "scale:"

#: The most episodes one sweep may hold (a million episodes of a few seconds each is weeks of CPU).
MAX_EPISODES = 1_000_000


def _coerce(axis: str, text: str) -> Any:
    kind = float if axis.startswith((SET_PREFIX, PLANT_PREFIX, SCALE_PREFIX, *STATE_PREFIXES)) else FIELDS[axis]
    try:
        value = kind(text) if kind is not int else float(text)
    except ValueError:
        raise ConfigError(f"axis {axis}: {text!r} is not a valid {kind.__name__}") from None
    if kind is int:
        if not value.is_integer():
            raise ConfigError(f"axis {axis}: {text} is not an integer ({axis} is an integer axis)")
        if value < 0:
            raise ConfigError(f"axis {axis}: {text} must be >= 0")
        return int(value)
    return value


def check_axis(axis: str) -> None:
    if axis in FIELDS or (axis.startswith(STATE_PREFIXES) and axis.partition(".")[2]):
        return  # a state field's name is checked against the mechanism with the settings
    for prefix in (SET_PREFIX, PLANT_PREFIX):
        if axis.startswith(prefix) and axis[len(prefix) :].count("/") in (1, 2):
            return
    if axis.startswith(SCALE_PREFIX) and axis[len(SCALE_PREFIX) :].count("/") == 2:
        return
    raise ConfigError(
        f"unknown grid axis {axis!r}; valid axes: {', '.join(FIELDS)}, init.FIELD, target.JOINT, set:KIND/NAME/ATTR (an override), "
        "plant:KIND/NAME/ATTR (an override of the plant alone), or scale:KIND/NAME/ATTR (a factor on one of the plant's physical "
        "parameters: body/NAME/mass, com, inertia, joint/NAME/damping, armature, frictionloss)"
    )


def parse_axis(text: str) -> tuple[str, list[Any]]:
    """`AXIS=v1,v2,...` or `AXIS=lo:hi:n` (n evenly spaced values, ends included)."""
    axis, sep, values = text.partition("=")
    axis = axis.strip()
    if not sep:
        raise ConfigError(f"axis {text!r}: expected AXIS=v1,v2,... or AXIS=lo:hi:n")
    check_axis(axis)
    values = values.strip()
    if values.count(":") == 2 and "," not in values:
        lo, hi, n = values.split(":")
        try:
            lo_f, hi_f, n_i = float(lo), float(hi), int(n)
        except ValueError:
            raise ConfigError(f"axis {text!r}: lo:hi:n needs two numbers and a count") from None
        if n_i < 1:
            raise ConfigError(f"axis {text!r}: empty grid (n = {n_i})")
        if n_i > MAX_EPISODES:
            raise ConfigError(f"axis {text!r}: {n_i} values; a sweep holds at most {MAX_EPISODES} episodes")
        out = [_coerce(axis, f"{v:.12g}") for v in np.linspace(lo_f, hi_f, n_i)]  # 0.2, not 0.19999999999999998
    else:
        out = [_coerce(axis, v.strip()) for v in values.split(",") if v.strip()]
    if not out:
        raise ConfigError(f"axis {text!r}: empty grid")
    return axis, out


def episode_id(setting: dict[str, Any]) -> str:
    """A stable id of a setting (independent of key order, backend and run)."""
    return hashlib.sha256(json.dumps(setting, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class SweepSpec:
    """What to run.

    Attributes:
        axes: (axis, values) pairs; the sweep is their product.
        fixed: setting fields common to every episode.
        sample: if > 0, draw this many settings uniformly from the product instead of running all of it.
        seed: seeds the sample draw and, for settings without a `seed` axis, each episode's seed.
    """

    axes: tuple[tuple[str, tuple[Any, ...]], ...]
    fixed: dict[str, Any] = field(default_factory=dict)
    sample: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        for axis, values in self.axes:
            check_axis(axis)
            if not values:
                raise ConfigError(f"grid axis {axis!r} is empty")
        for key in self.fixed:
            check_axis(key)
        if self.sample < 0:
            raise ConfigError(f"SweepSpec.sample must be >= 0, got {self.sample}")
        if math.prod(len(v) for _, v in self.axes) >= 2**62:
            raise ConfigError(f"the grid ({' x '.join(str(len(v)) for _, v in self.axes)}) is too large even to sample from")
        if self.sample > math.prod(len(v) for _, v in self.axes):
            raise ConfigError(
                f"SweepSpec.sample {self.sample} is more than the grid's {math.prod(len(v) for _, v in self.axes)} settings; "
                "a setting runs once (sample 0 runs them all)"
            )
        if self.sample and self.sample == math.prod(len(v) for _, v in self.axes):
            raise ConfigError(f"SweepSpec.sample {self.sample} is the whole grid, which sample 0 runs (in the grid's order)")
        if self.seed != 0 and not self.sample and "seed" in {*(a for a, _ in self.axes), *self.fixed}:
            raise ConfigError(f"SweepSpec.seed {self.seed}: every setting has its seed from the seed axis, and no sample is drawn")
        size = self.sample or math.prod(len(v) for _, v in self.axes)
        if size > MAX_EPISODES:
            what = f"SweepSpec.sample {self.sample}" if self.sample else f"the grid ({' x '.join(str(len(v)) for _, v in self.axes)})"
            raise ConfigError(f"{what} is {size:.3g} episodes; a sweep holds at most {MAX_EPISODES}")

    def settings(self) -> list[dict[str, Any]]:
        names = [a for a, _ in self.axes]
        sizes = [len(v) for _, v in self.axes]
        if self.sample:  # draw indices into the product without building it
            rng = np.random.default_rng(self.seed)
            total = math.prod(sizes)
            picks = rng.choice(total, size=self.sample, replace=False)
            combos = [tuple(v[i] for (_, v), i in zip(self.axes, np.unravel_index(int(k), sizes), strict=True)) for k in picks]
        else:
            combos = list(itertools.product(*[v for _, v in self.axes]))
        out = []
        for combo in combos:
            s = {**self.fixed, **dict(zip(names, combo, strict=True))}
            if "seed" not in s:
                s["seed"] = int(episode_id({**s, "sweep_seed": self.seed}), 16) % (2**31)
            out.append(s)
        return out


def _column_difference(table: list[str], run: list[str]) -> str:
    """Why a table cannot be resumed by this run, in words: the columns only one of them has."""
    only_table, only_run = [c for c in table if c not in run], [c for c in run if c not in table]
    parts = [f"only in the table: {', '.join(only_table)}"] if only_table else []
    parts += [f"only in this run: {', '.join(only_run)}"] if only_run else []
    what = "; ".join(parts) if parts else "the same columns in another order"
    return f"the existing table was written by another run ({what}); resume it with the same options, or write another table"


class RowTable:
    """A CSV of finished episodes, appended one whole row at a time.

    Args:
        path: the table.
        columns: the header (settings, then metrics); an existing table must have the same header.
    """

    def __init__(self, path: str | Path, columns: Sequence[str]) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        self.done: set[str] = set()
        if self.path.exists() and self.path.stat().st_size:
            self._load()

    def _load(self) -> None:
        raw = self.path.read_bytes()
        if not raw.endswith(b"\n"):  # a torn last row from a kill: drop it, atomically
            raw = raw[: raw.rfind(b"\n") + 1]
            tmp = self.path.with_name(f".{self.path.name}.tmp")
            tmp.write_bytes(raw)
            os.replace(tmp, self.path)
        reader = csv.DictReader(io.StringIO(raw.decode()))
        if reader.fieldnames != self.columns:
            raise ConfigError(f"{self.path}: {_column_difference(list(reader.fieldnames or []), self.columns)}")
        self.done = {row["episode_id"] for row in reader}

    def append(self, row: dict[str, Any]) -> None:
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=self.columns, extrasaction="ignore", lineterminator="\n")
        new = not self.path.exists() or self.path.stat().st_size == 0
        if new:
            writer.writeheader()
        writer.writerow({k: _cell(row.get(k)) for k in self.columns})
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)  # the umask applies, as for open()
        try:
            os.write(fd, buf.getvalue().encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        self.done.add(row["episode_id"])


def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v) if np.isfinite(v) else ""
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return v


def columns_for(settings: SweepSpec | Sequence[dict[str, Any]], metrics: Sequence[str] = ()) -> list[str]:
    """The table header: the id, every setting key (sorted), the metric columns."""
    if isinstance(settings, SweepSpec):
        settings = settings.settings()
    keys = sorted({k for s in settings for k in s} | {"seed"})
    return ["episode_id", *keys, *metrics]


@dataclass(frozen=True)
class Batching:
    """Run a sweep's episodes in lockstep batches: `fn` maps a list of settings to their metrics, in order (for
    closed-loop episodes `sweep_control.control_episodes`); `key` says which settings may share a batch; `size` is the
    most episodes per batch (1: `run_sweep`'s episode function, one at a time)."""

    fn: Callable[[list[dict[str, Any]]], list[dict[str, Any]]]
    key: Callable[[dict[str, Any]], Any]
    size: int = 1

    def __post_init__(self) -> None:
        if self.size < 1:
            raise ConfigError(f"Batching.size must be >= 1, got {self.size}")


def batches(todo: list[dict[str, Any]], batching: Batching, workers: int) -> list[list[dict[str, Any]]]:
    """The settings in batches of one key each, at most `batching.size` long, and at least one batch per worker where
    there are enough episodes (a few long batches would leave workers idle). A key's episodes are split evenly (66 at
    most 32 long: three of 22, not 32, 32 and a tail of 2 that would run at almost one-at-a-time cost)."""
    groups: dict[Any, list[dict[str, Any]]] = {}
    for s in todo:
        groups.setdefault(batching.key(s), []).append(s)
    size = max(1, min(batching.size, math.ceil(len(todo) / max(1, workers))))
    out = []
    for g in groups.values():
        parts = math.ceil(len(g) / size)
        bounds = [round(i * len(g) / parts) for i in range(parts + 1)]
        out += [g[a:b] for a, b in itertools.pairwise(bounds)]
    return out


def _run_batch(fn: Callable[[list[dict[str, Any]]], list[dict[str, Any]]], batch: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return fn(batch)


@on_one_thread
def run_sweep(
    spec: SweepSpec | Sequence[dict[str, Any]],
    out: str | Path,
    fn: EpisodeFn,
    metrics: Sequence[str],
    workers: int = 1,
    backend: str = "local",
    address: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    batching: Batching | None = None,
) -> tuple[int, int]:
    """Run every setting (of `spec`, or a list of settings) not yet in `out`; returns (episodes run now, rows in the table).

    `metrics` are the table's metric columns (the cells of `flatten_metrics(fn(setting))`; others are left out,
    missing ones left empty): for closed-loop episodes, `sweep_control.metric_columns(settings)`. With `batching` (size
    above 1) each worker task runs a batch of episodes (`batches`) through `batching.fn` instead, and its rows are
    written as the batch ends; the rows are the same.
    """
    if backend not in ("local", "ray"):
        raise ConfigError(f"unknown backend {backend!r}; valid: local, ray")
    settings = spec.settings() if isinstance(spec, SweepSpec) else list(spec)
    if not settings:
        raise ConfigError("the sweep is empty")
    table = RowTable(out, columns_for(settings, metrics))
    todo = [s for s in settings if episode_id(s) not in table.done]
    ran = 0
    if todo:
        if batching is not None and batching.size > 1:
            task: Callable[[Any], Any] = functools.partial(_run_batch, batching.fn)
            items: list[Any] = batches(todo, batching, workers)
        else:
            task, items = fn, todo
        source = run_local(task, items, workers) if backend == "local" else run_ray(task, items, workers, address)
        try:
            for item, result in source:
                pairs = zip(item, result, strict=True) if task is not fn else [(item, result)]
                for setting, row in pairs:
                    table.append({"episode_id": episode_id(setting), **setting, **flatten_metrics(row)})
                    ran += 1
                    if progress is not None:
                        progress(ran, int(bool(row.get("success"))))
        finally:
            source.close()  # an interrupt here, not inside the source, still ends the workers at once
    return ran, len(table.done)


def flatten_metrics(m: dict[str, Any]) -> dict[str, Any]:
    """An episode's metrics as table cells: a nested dict becomes one cell per key (`final_error: {"elbow": e}` ->
    `final_error.elbow`), one level deep; lists and deeper dicts stay whole (a JSON cell)."""
    out = dict(m)
    for key, value in m.items():
        if isinstance(value, dict):
            out |= {f"{key}.{sub}": v for sub, v in value.items()}
    return out


def read_rows(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))
