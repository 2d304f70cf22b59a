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

The episode function maps a setting to a dict of metrics (the keys of `tnctl control --json`);
backends only decide where it runs: a local process pool (default) or Ray tasks.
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
import signal
import socket
from collections.abc import Callable, Generator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tnctl.sim.errors import ConfigError
from tnctl.sim.model import DEFAULT_MECHANISM
from tnctl.threads import on_one_thread

#: Scalar setting fields a sweep may vary, with their types.
FIELDS: dict[str, type] = {
    "mechanism": str,
    "controller": str,
    "estimator": str,
    "params": str,
    "duration": float,
    "seed": int,
    "meas_noise": float,
    "torque_noise": float,
    "delay": float,
    "init.theta1": float,
    "init.theta2": float,
    "init.omega1": float,
    "init.omega2": float,
    "target.theta1": float,
    "target.theta2": float,
}
#: Prefixes of the state axes: any of the mechanism's field names follows (`init.elbow.vel`, `target.theta1`).
STATE_PREFIXES = ("init.", "target.")
SET_PREFIX = "set:"
PLANT_PREFIX = "plant:"
SCALE_PREFIX = "scale:"
#: Metric columns every row carries (missing ones are left empty), after the settings.
METRICS = (
    "success",
    "status",
    "settle_time_s",
    "final_error_theta1",
    "final_error_theta2",
    "cost",
    "torque_saturation_fraction",
    "fallbacks",
)  # wall-clock timings are left out on purpose: rows must be a pure function of the setting
if TYPE_CHECKING:
    from tnctl.experiments.control_settings import ControlSettings

EpisodeFn = Callable[[dict[str, Any]], dict[str, Any]]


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
        raise ConfigError(f"--grid {text!r}: expected AXIS=v1,v2,... or AXIS=lo:hi:n")
    check_axis(axis)
    values = values.strip()
    if values.count(":") == 2 and "," not in values:
        lo, hi, n = values.split(":")
        try:
            lo_f, hi_f, n_i = float(lo), float(hi), int(n)
        except ValueError:
            raise ConfigError(f"--grid {text!r}: lo:hi:n needs two numbers and a count") from None
        if n_i < 1:
            raise ConfigError(f"--grid {text!r}: empty grid (n = {n_i})")
        if n_i > MAX_EPISODES:
            raise ConfigError(f"--grid {text!r}: {n_i} values; a sweep holds at most {MAX_EPISODES} episodes")
        out = [_coerce(axis, f"{v:.12g}") for v in np.linspace(lo_f, hi_f, n_i)]  # 0.2, not 0.19999999999999998
    else:
        out = [_coerce(axis, v.strip()) for v in values.split(",") if v.strip()]
    if not out:
        raise ConfigError(f"--grid {text!r}: empty grid")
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
            raise ConfigError(f"--sample must be >= 0, got {self.sample}")
        if math.prod(len(v) for _, v in self.axes) >= 2**62:
            raise ConfigError(f"the grid ({' x '.join(str(len(v)) for _, v in self.axes)}) is too large even to sample from")
        if self.sample > math.prod(len(v) for _, v in self.axes):
            raise ConfigError(
                f"--sample {self.sample} is more than the grid's {math.prod(len(v) for _, v in self.axes)} settings; "
                "a setting runs once (drop --sample to run them all)"
            )
        size = self.sample or math.prod(len(v) for _, v in self.axes)
        if size > MAX_EPISODES:
            what = f"--sample {self.sample}" if self.sample else f"the grid ({' x '.join(str(len(v)) for _, v in self.axes)})"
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
            raise ConfigError(
                f"{self.path}: existing table has other columns than this sweep ({reader.fieldnames} vs {self.columns}); "
                "use another --out or the same sweep options"
            )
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


def columns_for(settings: SweepSpec | Sequence[dict[str, Any]]) -> list[str]:
    """The table header: the id, every setting key (sorted), the metrics."""
    if isinstance(settings, SweepSpec):
        settings = settings.settings()
    keys = sorted({k for s in settings for k in s} | {"seed"})
    return ["episode_id", *keys, *METRICS]


def _run_local(fn: EpisodeFn, settings: list[dict], workers: int) -> Generator[tuple[dict, dict], None, None]:
    workers = min(workers, len(settings))  # no idle processes: a pool forks all of its workers at once
    if workers <= 1:
        _worker_init()  # in-process episodes get the same single torch thread as pool workers
        for s in settings:
            yield s, fn(s)
        return
    import multiprocessing as mp

    # fork where the platform has it: workers start instantly with the parent's imports (torch,
    # mujoco) instead of paying seconds of imports each; the parent has run torch single-threaded
    # only (validation), so there is no OpenMP pool for the children to inherit.
    method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context(method), initializer=_pool_worker_init)
    try:
        futures = {pool.submit(fn, s): s for s in settings}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()
    except BaseException:  # Ctrl-C, an error, or the caller stopping early (GeneratorExit)
        _stop(pool)
        raise
    pool.shutdown()


def _stop(pool: ProcessPoolExecutor) -> None:
    """End the pool now: the running episodes are killed (their rows were never written), none is started.

    `shutdown` alone waits for every queued episode to finish: seconds to minutes after a Ctrl-C.
    """
    procs = list((getattr(pool, "_processes", None) or {}).values())  # the executor has no public way to kill its workers
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()
    for proc in procs:
        proc.join(timeout=1.0)


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)  # one episode per core; small tensors gain nothing from threads


def _pool_worker_init() -> None:
    # A Ctrl-C reaches the whole process group: the parent alone handles it (and ends the workers),
    # so the terminal does not fill with a traceback per worker.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _worker_init()


def _run_ray(fn: EpisodeFn, settings: list[dict], workers: int, address: str | None) -> Generator[tuple[dict, dict], None, None]:
    try:
        import ray
    except ImportError:
        raise ConfigError("--backend ray needs Ray: pip install '.[ray]'") from None
    started = False
    if not ray.is_initialized():
        if address and address != "auto":
            check_ray_address(address)
        try:
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as err:
            raise ConfigError(f"cannot reach Ray at {address!r}: {' '.join(str(err).split())[:200]}") from None
        started = True
    try:
        remote = ray.remote(num_cpus=1)(_ray_task)
        pending = {remote.remote(fn, s): s for s in settings}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                yield pending.pop(ref), ray.get(ref)
    finally:
        if started:
            ray.shutdown()


def check_ray_address(address: str, timeout: float = 3.0) -> None:
    """A TCP connect to `[ray://]host:port` first: ray.init itself waits minutes on a dead address."""
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise ConfigError(f"Ray address {address!r} must be host:port (or ray://host:port, or auto)")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as err:
        raise ConfigError(f"cannot reach Ray at {address!r}: {err.strerror or err}") from None


def _ray_task(fn: EpisodeFn, setting: dict) -> dict:
    _worker_init()
    return fn(setting)


@on_one_thread
def run_sweep(
    spec: SweepSpec | Sequence[dict[str, Any]],
    out: str | Path,
    fn: EpisodeFn,
    workers: int = 1,
    backend: str = "local",
    address: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[int, int]:
    """Run every setting (of `spec`, or a list of settings) not yet in `out`; returns (episodes run now, rows in the table)."""
    if backend not in ("local", "ray"):
        raise ConfigError(f"unknown --backend {backend!r}; valid: local, ray")
    settings = spec.settings() if isinstance(spec, SweepSpec) else list(spec)
    if not settings:
        raise ConfigError("the sweep is empty")
    table = RowTable(out, columns_for(settings))
    todo = [s for s in settings if episode_id(s) not in table.done]
    ran = 0
    if todo:
        source = _run_local(fn, todo, workers) if backend == "local" else _run_ray(fn, todo, workers, address)
        try:
            for setting, metrics in source:
                table.append({"episode_id": episode_id(setting), **setting, **flatten_metrics(metrics)})
                ran += 1
                if progress is not None:
                    progress(ran, int(bool(metrics.get("success"))))
        finally:
            source.close()  # an interrupt here, not inside the source, still ends the workers at once
    return ran, len(table.done)


def flatten_metrics(m: dict[str, Any]) -> dict[str, Any]:
    """`control --json` metrics into table cells (the final error per joint becomes `final_error_theta1`, ... by
    joint index; the table keeps the first two)."""
    out = dict(m)
    fe = m.get("final_error")
    values = list(fe.values()) if isinstance(fe, dict) else list(fe) if isinstance(fe, (list, tuple)) else []
    for i, v in enumerate(values):
        out[f"final_error_theta{i + 1}"] = v
    return out


def read_rows(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# -- closed-loop episodes as sweep settings ------------------------------------------------------------
#: Setting fields and their defaults when no axis names them (the regulation scenario of the paper).
DEFAULTS: dict[str, Any] = {"controller": "mpc", "estimator": "ukf", "params": "nominal", "duration": 5.0}


def control_settings(setting: dict[str, Any]) -> ControlSettings:
    """The `ControlSettings` of a sweep setting (validated)."""
    from tnctl.experiments.control_settings import ControlSettings, design_mechanism

    s = {**DEFAULTS, **setting}
    mech = design_mechanism(str(s.get("mechanism", DEFAULT_MECHANISM)), "")  # the file as written, built once per worker
    init, target = np.array(mech.start), np.zeros(mech.n)
    for key, value in s.items():
        prefix, _, name = key.partition(".")
        if f"{prefix}." not in STATE_PREFIXES:
            continue
        if name not in mech.aliases or (prefix == "target" and mech.aliases[name] >= mech.n):
            valid = mech.state_fields if prefix == "init" else mech.joint_names
            raise ConfigError(
                f"sweep setting {key}: {mech.name} has no {'field' if prefix == 'init' else 'joint'} {name!r}; valid: {', '.join(valid)}"
            )
        (init if prefix == "init" else target)[mech.aliases[name]] = float(value)

    def overrides(prefix: str) -> tuple[str, ...]:
        return tuple(f"{k[len(prefix) :]}={v!r}" for k, v in sorted(s.items()) if k.startswith(prefix))

    scaled = {k[len(SCALE_PREFIX) :]: float(v) for k, v in sorted(s.items()) if k.startswith(SCALE_PREFIX)}
    if scaled:
        from tnctl.sim.scaling import scaled_set

        design = _design_plant(str(s.get("mechanism", DEFAULT_MECHANISM)), s["params"], overrides(SET_PREFIX))
        plant_sets = overrides(PLANT_PREFIX) + tuple(scaled_set(design, key, f) for key, f in scaled.items())
    else:
        plant_sets = overrides(PLANT_PREFIX)
    kw: dict[str, Any] = {k: s[k] for k in ("meas_noise", "torque_noise", "delay") if k in s}
    if s.get("estimator_config"):
        from tnctl.control.assembly import closed_loop_estimator_config
        from tnctl.experiments.control_settings import with_estimator_file

        path = str(s["estimator_config"])
        kw |= {"estimator_config_file": path, "estimator_config": with_estimator_file(closed_loop_estimator_config(), path)}
    return ControlSettings(
        controller=s["controller"], estimator=s["estimator"], params=s["params"], sets=overrides(SET_PREFIX),
        plant_sets=plant_sets, init=tuple(init), target=tuple(target), duration=float(s["duration"]), seed=int(s["seed"]),
        model=s.get("model"), mechanism=str(s.get("mechanism", DEFAULT_MECHANISM)), **kw,
    )  # fmt: skip


@functools.cache
def _design_plant(mechanism: str, params: str, sets: tuple[str, ...]) -> Any:
    """The plant the controllers of a setting are designed for (built once per worker), which `scale:` axes scale."""
    from tnctl.sim.model import ModelSpec, build

    return build(ModelSpec(params=params, sets=sets, mechanism=mechanism))


def control_episode(setting: dict[str, Any]) -> dict[str, Any]:
    """One `tnctl control` episode from a sweep setting; returns its `--json` metrics (without settings)."""
    from tnctl.experiments.closed_loop import run_control

    metrics = run_control(control_settings(setting)).metrics
    metrics.pop("settings", None)
    return metrics


def stamp_models(settings: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The settings with the weights hash of the Tustin-Net each episode loads (`model_sha256`).

    It is part of each episode's id: a table resumed after the model changed runs its episodes again
    instead of reusing rows of the old model (`tnctl robustness` then scores only the new ones).
    """
    from tnctl.models.checkpoint import read_config, shipped_model
    from tnctl.sim.model import shipped_name

    cache: dict[str, str] = {}
    out = []
    for setting in settings:
        name = shipped_name(str(setting.get("mechanism", DEFAULT_MECHANISM)))
        path = str(setting.get("model") or (shipped_model(name) if name is not None else "<none>"))
        if not setting.get("model") and not Path(path, "config.json").is_file():
            out.append(setting)  # a mechanism that ships no Tustin-Net: only its model-free controllers can run
            continue
        if path not in cache:
            cache[path] = read_config(path)["weights_sha256"][:16]
        out.append({**setting, "model_sha256": cache[path]})
    return out


def stamp_estimator_file(settings: list[dict[str, Any]], path: str | None) -> list[dict[str, Any]]:
    """The settings with the estimator-config file `path` (`--estimator-config`) on every episode that runs an estimator
    (`mpc` with `ukf`, `ekf` or `jukf`), and its hash (`estimator_config_sha256`: part of the episode id, as the
    model's); the others (the LQR, the MPC on the true state or the design model) unchanged. None: all unchanged."""
    if path is None:
        return settings
    from tnctl.estimation.config_file import load_estimator_file
    from tnctl.sim.io import sha256_file

    load_estimator_file(path)  # one line now if it is bad, before any row
    sha = sha256_file(path)[:16]
    runs = lambda x: {**DEFAULTS, **x}["controller"] == "mpc" and {**DEFAULTS, **x}["estimator"] != "none"  # noqa: E731
    return [{**x, "estimator_config": path, "estimator_config_sha256": sha} if runs(x) else x for x in settings]


@on_one_thread
def validate_settings(settings: list[dict[str, Any]]) -> None:
    """Fail on a bad setting before any episode runs, so that no row is written.

    Every setting must convert, every plant (with its plant-only overrides) and plant config must
    build, and every controller must build on its design plant: that is where a target the
    controller's model cannot hold within the torque limits is refused.
    """
    from tnctl.experiments.closed_loop import build_controller, load_tn
    from tnctl.sim.model import ModelSpec, PlantModel, build
    from tnctl.sim.plant import PlantConfig

    # Single-threaded like the workers (on_one_thread); it also leaves no OpenMP pool for forked workers to inherit.
    design: dict[tuple[str, str, tuple[str, ...]], PlantModel] = {}
    nets: dict[tuple[str | None, str], Any] = {}
    checked: set[tuple] = set()
    for cs in map(control_settings, settings):
        plant_config = PlantConfig(meas_noise_std=cs.plant_meas_noise(), torque_noise_std=cs.torque_noise, delay=cs.delay)
        plant_key = (cs.mechanism, cs.params, cs.sets)
        if plant_key not in design:
            design[plant_key] = cs.design_plant()
        plant_config.delay_substeps(design[plant_key].model.opt.timestep)  # a delay whose pipeline cannot fit
        if cs.plant_sets and (*plant_key, cs.plant_sets) not in checked:
            checked.add((*plant_key, cs.plant_sets))
            build(ModelSpec(params=cs.params, sets=cs.sets + cs.plant_sets, mechanism=cs.mechanism))  # the plant itself must build too
        key = (cs.mechanism, cs.controller, cs.estimator, cs.model, cs.params, cs.sets, cs.target)
        if key in checked:
            continue
        checked.add(key)
        mech = design[plant_key].mechanism
        if cs.controller == "mpc" and (cs.model, cs.mechanism) not in nets:
            nets[(cs.model, cs.mechanism)] = load_tn(cs.model, mech, cs.mechanism)
        build_controller(cs, design[plant_key], nets.get((cs.model, cs.mechanism)) if cs.controller == "mpc" else None)
