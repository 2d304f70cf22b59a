"""The dataset folder (`episodes.npz` + `meta.json`): `Dataset`, its splits, saving and loading with checks.

The episodes come from `tnctl.learning.collection.collect` (what each kind of episode is: its docstring). Observations
saved for training are the noisy angle measurements and the applied (saturated) torques; the true state is saved for
evaluation only.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tnctl.sim.errors import ConfigError
from tnctl.sim.io import atomic_directory, checked_payload, read_manifest, sha256_file

FORMAT = "tnctl-dataset"
VERSION = 1
META_FILE = "meta.json"
ARRAYS_FILE = "episodes.npz"
EPISODE_KINDS = ("open_loop", "lqr", "lqr_target")
ARRAY_NAMES = ("measurement", "torque", "true_state", "kind", "target", "release_time")


def check_split(train_seconds: float, duration: float, dt: float, what: str = "split") -> None:
    """The split must leave at least a few steps on both sides (`ConfigError` naming `what` otherwise)."""
    if not np.isfinite(train_seconds) or train_seconds <= 0:
        raise ConfigError(f"{what} {train_seconds} s must be > 0")
    if train_seconds > duration - 2 * dt + 1e-9:
        raise ConfigError(f"{what} {train_seconds} s is not shorter than the {duration:g} s episodes: nothing left for validation")
    if abs(train_seconds / dt - round(train_seconds / dt)) > 1e-6:
        raise ConfigError(f"{what} {train_seconds} s is not a whole number of control periods ({dt} s)")


@dataclass
class Dataset:
    """Episodes of equal length (E episodes, T control steps, n joints, m actuators).

    Attributes:
        measurement: `(E, T+1, n)` noisy positions, rad (the only observation training uses).
        torque: `(E, T, m)` applied torques, N m; `torque[:, k]` acts over `[k dt, (k+1) dt)`.
        true_state: `(E, T+1, 2n)` `[theta..., omega...]`, for evaluation only.
        kind: `(E,)` index into `EPISODE_KINDS`.
        target: `(E, n)` LQR target angles (NaN for open-loop episodes).
        release_time: `(E,)` open-loop release time, s (NaN for closed-loop episodes).
        meta: the `meta.json` contents (see `collect`).
    """

    measurement: np.ndarray
    torque: np.ndarray
    true_state: np.ndarray
    kind: np.ndarray
    target: np.ndarray
    release_time: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def n_dof(self) -> int:
        return self.measurement.shape[-1]

    @property
    def n_u(self) -> int:
        return self.torque.shape[-1]

    @property
    def n_episodes(self) -> int:
        return self.measurement.shape[0]

    @property
    def n_steps(self) -> int:
        return self.torque.shape[1]

    @property
    def dt(self) -> float:
        return float(self.meta["dt"])

    @property
    def train_steps(self) -> int:
        return int(self.meta["split"]["train_steps"])

    def with_split(self, train_seconds: float, what: str = "split") -> Dataset:
        """The same episodes with another train/validation split (`ConfigError` naming `what` if it does not fit)."""
        check_split(train_seconds, self.n_steps * self.dt, self.dt, what)
        meta = json.loads(json.dumps(self.meta))
        steps = round(train_seconds / self.dt)
        meta["split"] = {"train_seconds": train_seconds, "train_steps": steps, "val_steps": self.n_steps - steps}
        return Dataset(self.measurement, self.torque, self.true_state, self.kind, self.target, self.release_time, meta)

    def torque_scale(self) -> tuple[float, ...]:
        """Per-actuator torque normalisation of the plant: the larger of |min| and |max| of each actuator, N m."""
        limits = self.meta.get("torque_limits")
        if limits is None:  # datasets from before mechanisms: the double pendulum's links
            links = [self.meta["plant"][f"link{i + 1}"] for i in range(self.n_dof)]
            return tuple(float(max(abs(lk["torque_min"]), abs(lk["torque_max"]))) for lk in links)
        return tuple(float(max(abs(lo), abs(hi))) for lo, hi in zip(limits["min"], limits["max"], strict=True))

    @property
    def mechanism(self) -> dict:
        """The mechanism record (`tnctl.sim.mechanism.Mechanism.record`); older datasets are the double pendulum's."""
        return self.meta.get("mechanism") or {
            "name": "double_pendulum", "xml_sha256": self.meta.get("xml_hash", ""),
            "joints": ["shoulder", "elbow"], "actuators": ["shoulder", "elbow"],
        }  # fmt: skip

    def episodes(self, kind: str) -> np.ndarray:
        """Indices of the episodes of `kind`."""
        return np.flatnonzero(self.kind == EPISODE_KINDS.index(kind))

    def split(self, which: str) -> tuple[slice, slice]:
        """(sample slice, torque slice) of the `train` or `validation` split (the boundary sample is shared)."""
        s = self.train_steps
        if which == "train":
            return slice(0, s + 1), slice(0, s)
        if which == "validation":
            return slice(s, self.n_steps + 1), slice(s, self.n_steps)
        raise ValueError(f"unknown split {which!r}")

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in ARRAY_NAMES}

    def hash(self) -> str:
        """sha256 of the arrays' file (identifies the training data in model metadata).

        Raises:
            ConfigError: a dataset not saved yet (the hash is the file's, which `save` writes).
        """
        if "arrays_sha256" not in self.meta:
            raise ConfigError("the dataset has no hash before it is saved (its hash is its file's): call Dataset.save(folder) first")
        return self.meta["arrays_sha256"]

    def save(self, out_dir: str | Path, overwrite: bool = False) -> Path:
        """Write `episodes.npz` + `meta.json` atomically into `out_dir` (an earlier dataset there only with `overwrite`)."""
        with atomic_directory(out_dir, META_FILE, "dataset folder", overwrite) as tmp:
            # Any for the call: mypy would match `**arrays` against savez's `allow_pickle: bool` as well.
            arrays: dict[str, Any] = self.arrays()
            with open(tmp / ARRAYS_FILE, "wb") as f:
                np.savez(f, **arrays)
            meta = {**self.meta, "arrays_file": ARRAYS_FILE, "arrays_sha256": sha256_file(tmp / ARRAYS_FILE)}
            (tmp / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
            self.meta = meta
        return Path(out_dir)

    @classmethod
    def load(cls, path: str | Path, n_dof: int | None = None) -> Dataset:
        """Read and check a dataset folder (`ConfigError` if missing, incompatible, tampered or inconsistent)."""
        path = Path(path)
        _, meta = read_manifest(path, META_FILE, FORMAT, VERSION, "dataset", ("n_dof", "dt", "split", "arrays_sha256"), n_dof)
        arrays_path = checked_payload(path, meta, "arrays_file", ARRAYS_FILE, "arrays_sha256", META_FILE)
        try:
            with np.load(arrays_path, allow_pickle=False) as z:
                arrays = {name: z[name] for name in ARRAY_NAMES}
        except (KeyError, ValueError, OSError) as err:
            raise ConfigError(f"{arrays_path}: unreadable or missing arrays: {err}") from None
        ds = cls(**arrays, meta=meta)
        e, t, _m = ds.torque.shape
        n = ds.measurement.shape[-1]
        shapes = {
            "measurement": (e, t + 1, n), "true_state": (e, t + 1, 2 * n), "kind": (e,), "target": (e, n), "release_time": (e,),
        }  # fmt: skip
        for name, shape in shapes.items():
            if getattr(ds, name).shape != shape:
                raise ConfigError(f"{arrays_path}: array {name} has shape {getattr(ds, name).shape}, expected {shape}")
        if n != meta["n_dof"]:
            raise ConfigError(f"{arrays_path}: arrays have {n} DOF, meta.json says {meta['n_dof']}")
        check_split(float(meta["split"]["train_seconds"]), t * ds.dt, ds.dt)
        return ds
