"""The conventions every part shares (docs/architecture.md, "Conventions"): state fields, the control
period, the paper's start state, and angle arithmetic (which positions wrap: `wrap_positions`). One
home for each, imported everywhere else."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

#: The state vector's fields, in order: positions first, then velocities (rad, rad/s).
STATE_FIELDS = ("theta1", "theta2", "omega1", "omega2")
#: The angle fields (the first half of the state).
ANGLE_FIELDS = STATE_FIELDS[:2]
#: The control period Ts, s: every controller, estimator and model steps at it.
CONTROL_PERIOD = 0.01
#: The paper's start state `[theta1, theta2, omega1, omega2]`: the default `--init` of every command.
PAPER_START = (0.1, -0.1, 0.0, 0.0)


def index_fields(n: int) -> tuple[str, ...]:
    """`theta1 .. thetan, omega1 .. omegan`: a state's fields by joint index, which every mechanism accepts
    (`tnctl.sim.mechanism.Mechanism.aliases`); the double pendulum's `STATE_FIELDS` for n = 2."""
    return tuple(f"theta{i + 1}" for i in range(n)) + tuple(f"omega{i + 1}" for i in range(n))


def wrap_angle(a: Any) -> Any:
    """Angles into [-pi, pi), for floats, numpy arrays and torch tensors alike (`%` keeps the divisor's sign
    in both, and its gradient in torch is 1)."""
    if isinstance(a, (list, tuple)):
        a = np.asarray(a, dtype=float)
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def wrap_positions(q: Any, angular: Sequence[bool] | None = None) -> Any:
    """Positions (or position differences) `(..., n)` with the angles wrapped into [-pi, pi) and the slides'
    lengths left alone; numpy arrays and torch tensors alike.

    `angular` is the mechanism's per-joint mask (`tnctl.sim.mechanism.Mechanism.angular`, True for a hinge); None,
    or all True, wraps every entry exactly as `wrap_angle` does (the all-hinge mechanisms' arithmetic is
    unchanged to the bit). The one place that decides what wraps: every error, residual and innovation
    of a position goes through it.
    """
    if angular is None or all(angular):
        return wrap_angle(q)
    if isinstance(q, (list, tuple)):
        q = np.asarray(q, dtype=float)
    if len(angular) != q.shape[-1]:
        raise ValueError(f"wrap_positions: {len(angular)} mask entries for {q.shape[-1]} positions")
    if type(q).__module__.startswith("torch"):  # torch is not imported here: the plant's side never needs it
        import torch

        mask = torch.tensor(angular, dtype=torch.bool, device=q.device)
        return torch.where(mask, wrap_angle(q), q)
    return np.where(np.asarray(angular, dtype=bool), wrap_angle(q), q)


def state_error(x: np.ndarray, target: np.ndarray, angular: Sequence[bool] | None = None) -> np.ndarray:
    """`x - target` with the position part's angles wrapped (`wrap_positions`; `angular` None: every position
    is a hinge angle), shapes `(..., 2n)` (numpy)."""
    e = np.asarray(x, dtype=float) - np.asarray(target, dtype=float)
    n = e.shape[-1] // 2
    e[..., :n] = wrap_positions(e[..., :n], angular)
    return e


def format_number(v: float) -> str:
    """The shortest text that reads back as exactly `v` (`0.1`, `10`, `1e-11`)."""
    text = repr(float(v))
    return text[:-2] if text.endswith(".0") else text


def format_state(x: Any, fields: tuple[str, ...] = STATE_FIELDS) -> str:
    """`theta1=0.1,theta2=-0.1,omega1=0,omega2=0`: a state as the `--init` option takes it (exactly)."""
    return ",".join(f"{n}={format_number(v)}" for n, v in zip(fields, x, strict=True))
