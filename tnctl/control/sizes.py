"""The sizes of a mechanism as the control package reads them from a model: n joints, m <= n actuators."""

from __future__ import annotations

from tnctl.sim.dynamics import Dynamics
from tnctl.sim.errors import ConfigError


def mechanism_sizes(dynamics: Dynamics) -> tuple[int, int]:
    """`(n, m)`: joints `n_dof` (state `2n`) and actuators `n_u` (torque `m`) of `dynamics`.

    The one place the control package reads them. A model without `n_u` (older models, written for
    the fully actuated double pendulum) has one actuator per joint.

    Raises:
        ConfigError: `n < 1`, or `m` outside `1..n`.
    """
    n = int(dynamics.n_dof)
    m = int(getattr(dynamics, "n_u", n))
    if n < 1 or not 1 <= m <= n:
        raise ConfigError(f"{type(dynamics).__name__}: needs n_dof >= 1 and 1 <= n_u <= n_dof, got n_dof={n}, n_u={m}")
    return n, m
