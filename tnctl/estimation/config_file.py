"""The estimator-config file: tuned noises and sigma points, with what they were tuned on (JSON).

`tnctl tune-estimator` writes one; `estimate`, `control`, `sweep` and `robustness` read it with
`--estimator-config FILE` (docs/estimation.md#learning-the-estimator). It holds only what was learned: a
value it does not hold (P0 unless `--learn p0`, say) stays whatever the command would use without it.

    {"format": "tnctl-estimator-config", "version": 1,
     "estimator": "ukf",                                   # the filter it was tuned for
     "mechanism": {"name", "joints", "actuators"},         # the mechanism of the dataset
     "model": {"path", "weights_sha256"},                  # the model the filter ran on
     "dataset": {"path", "arrays_sha256", "seed"},
     "learned": ["q", "q_speed", "r", "sigma"],            # of LEARNABLE
     "loss": {...}, "tuning": {...},                       # how (free-form records)
     "values": {"Q": [[..]], "q_speed": [..], "R": [[..]], "P0": [[..]], "alpha": a, "beta": b, "kappa": k,
                "disturbance_q": [..], "disturbance_rho": [..], "disturbance_q_speed": [..]}}

Loading checks the format, every key (an unknown one is refused: a misspelt "vaules" must not be
silently ignored), the covariances (symmetric positive definite, through `EstimatorConfig`) and, where the
caller says which, that the mechanism and the model are the ones the file was tuned on. Every failure is one
`ConfigError` line naming the file. The file is JSON: loading it executes nothing.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tnctl.estimation.config import FILTER_KINDS, EstimatorConfig
from tnctl.sim.errors import ConfigError

FORMAT = "tnctl-estimator-config"
VERSION = 1
#: What `--learn` may name: the process noise, its speed-scaled part (`EstimatorConfig.q_speed`), the measurement
#: noise, the initial covariance, the sigma points (alpha, beta, kappa), the disturbance state
#: (`EstimatorConfig.disturbance_q`, `disturbance_rho`).
LEARNABLE = ("q", "q_speed", "r", "p0", "sigma", "disturbance")
#: The values each learnable item puts in the file.
VALUES_OF = {
    "q": ("Q",), "q_speed": ("q_speed",), "r": ("R",), "p0": ("P0",), "sigma": ("alpha", "beta", "kappa"),
    "disturbance": ("disturbance_q", "disturbance_rho", "disturbance_q_speed"),
}  # fmt: skip
TOP_KEYS = ("format", "version", "estimator", "mechanism", "model", "dataset", "learned", "loss", "tuning", "values")
VALUE_KEYS = ("Q", "q_speed", "R", "P0", "alpha", "beta", "kappa", "disturbance_q", "disturbance_rho", "disturbance_q_speed")


@dataclass(frozen=True)
class EstimatorFile:
    """A loaded, checked estimator-config file.

    Attributes:
        path: where it was read.
        estimator: the filter it was tuned for ("ukf", "ekf", "jukf").
        mechanism: `{"name", "joints", "actuators"}` of its dataset.
        model: `{"path", "weights_sha256"}` of the model it was tuned with.
        learned: the items of `LEARNABLE` it holds.
        values: `Q` `(2n, 2n)`, `R` `(n, n)`, `P0` as nested lists; `q_speed`, `disturbance_q`, `disturbance_rho`,
            `disturbance_q_speed` `(n,)` lists; `alpha`, `beta`, `kappa` floats (those learned).
        record: the whole JSON object.
    """

    path: str
    estimator: str
    mechanism: dict
    model: dict
    learned: tuple[str, ...]
    values: dict
    record: dict

    def apply(self, config: EstimatorConfig) -> EstimatorConfig:
        """`config` with the file's values in place of its own (`ConfigError` naming the file if they do not fit)."""
        try:
            return dataclasses.replace(config, **{k: _as_tuple(v) for k, v in self.values.items()})
        except ConfigError as err:
            raise ConfigError(f"estimator config file {self.path}: {err}") from None

    def check_for(self, mechanism: dict | None = None, weights_sha256: str | None = None) -> None:
        """Refuse (one line) a run on another mechanism (joints, actuators) or another model than the file's.

        Any filter may use any file: the EKF reads its noises and ignores sigma points it has none of; the jUKF
        ignores a disturbance state (it adapts the model's head instead)."""
        if mechanism is not None:
            mine = (self.mechanism.get("joints"), self.mechanism.get("actuators"))
            if mine != (list(mechanism["joints"]), list(mechanism["actuators"])):
                raise ConfigError(
                    f"estimator config file {self.path} was tuned on mechanism {self.mechanism.get('name')!r} "
                    f"(joints {', '.join(mine[0] or [])}); this run's is {mechanism['name']!r} (joints {', '.join(mechanism['joints'])})"
                )
        if weights_sha256 is not None and self.model.get("weights_sha256") != weights_sha256:
            raise ConfigError(
                f"estimator config file {self.path} was tuned with the model {self.model.get('path')} "
                f"(weights {str(self.model.get('weights_sha256'))[:12]}); this run's model has weights {weights_sha256[:12]}"
            )


def _as_tuple(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(tuple(float(x) for x in row) if isinstance(row, list) else float(row) for row in v)
    return float(v)


def _fail(path: str | Path, what: str) -> ConfigError:
    return ConfigError(f"estimator config file {path}: {what}")


def load_estimator_file(path: str | Path) -> EstimatorFile:  # noqa: C901 (one check after another)
    """Read and check an estimator-config file (format, keys, values; the covariances positive definite)."""
    try:
        text = Path(path).read_text()
    except OSError as err:
        raise _fail(path, f"cannot read it ({err.strerror or err})") from None
    try:
        rec = json.loads(text)
    except json.JSONDecodeError as err:
        raise _fail(path, f"not JSON ({err.msg} at line {err.lineno})") from None
    if not isinstance(rec, dict) or rec.get("format") != FORMAT:
        found = rec.get("format") if isinstance(rec, dict) else None
        raise _fail(path, f"not an estimator-config file (format {found!r}, expected {FORMAT!r})")
    if rec.get("version") != VERSION:
        raise _fail(path, f"version {rec.get('version')!r} is not supported (this tnctl reads {VERSION})")
    unknown = sorted(set(rec) - set(TOP_KEYS))
    if unknown:
        raise _fail(path, f"unknown key(s) {', '.join(unknown)}; valid: {', '.join(TOP_KEYS)}")
    for key in ("estimator", "mechanism", "model", "learned", "values"):
        if key not in rec:
            raise _fail(path, f"missing {key!r}")
    if rec["estimator"] not in FILTER_KINDS:
        raise _fail(path, f"estimator {rec['estimator']!r} is unknown; valid: {', '.join(FILTER_KINDS)}")
    mech, model, values = rec["mechanism"], rec["model"], rec["values"]
    if not (isinstance(mech, dict) and isinstance(mech.get("joints"), list) and isinstance(mech.get("actuators"), list)):
        raise _fail(path, "mechanism must hold the lists joints and actuators")
    if not (isinstance(model, dict) and isinstance(model.get("weights_sha256"), str)):
        raise _fail(path, "model must hold weights_sha256")
    learned = rec["learned"]
    if not isinstance(learned, list) or not learned or any(x not in LEARNABLE for x in learned):
        raise _fail(path, f"learned {learned!r}: a non-empty list of {', '.join(LEARNABLE)}")
    if not isinstance(values, dict):
        raise _fail(path, "values must be an object")
    unknown = sorted(set(values) - set(VALUE_KEYS))
    if unknown:
        raise _fail(path, f"unknown value(s) {', '.join(unknown)}; valid: {', '.join(VALUE_KEYS)}")
    expected = {v for item in learned for v in VALUES_OF[item]}
    if set(values) != expected:
        raise _fail(path, f"values {', '.join(sorted(values))} do not match learned {', '.join(learned)} ({', '.join(sorted(expected))})")
    n = len(mech["joints"])
    for key, value in values.items():
        if key in ("Q", "R", "P0"):
            size = n if key == "R" else 2 * n
            ok = isinstance(value, list) and len(value) == size
            ok = ok and all(isinstance(r, list) and len(r) == size and all(_is_number(x) for x in r) for r in value)
            if not ok:
                raise _fail(path, f"{key} must be a {size}x{size} matrix of finite numbers for the mechanism's {n} joints")
        elif key in ("q_speed", "disturbance_q", "disturbance_q_speed"):
            if not (isinstance(value, list) and len(value) == n and all(_is_number(x) and x >= 0 for x in value)):
                raise _fail(path, f"{key} must be {n} numbers >= 0, one per joint")
        elif key == "disturbance_rho":
            if not (isinstance(value, list) and len(value) == n and all(_is_number(x) and 0 <= x < 1 for x in value)):
                raise _fail(path, f"{key} must be {n} numbers in [0, 1), one per joint")
        elif not _is_number(value):
            raise _fail(path, f"{key} must be a finite number, got {value!r}")
    out = EstimatorFile(str(path), rec["estimator"], mech, model, tuple(learned), values, rec)
    out.apply(EstimatorConfig())  # symmetry, positive definiteness, alpha > 0, n + kappa > 0: EstimatorConfig's checks
    return out


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
