"""The Tustin-Net (paper eq. 3-4; docs/learning.md), for any number of joints n and actuators m <= n.

Per joint, in normalised units (angles / pi, velocities / 2 pi, torques / limit, so `Kv = 2`):

    omega(k+1) = omega(k) + f(sin theta(k), cos theta(k), omega(k), u(k))        (Euler)
    theta(k+1) = theta(k) + Ts Kv (omega(k+1) + omega(k)) / 2                    (Tustin)

`f` is a fully connected net over the 3n + m inputs `[sin theta (n), cos theta (n), omega (n), u (m)]`
(an under-actuated mechanism such as the acrobot has fewer torques than joints): `hidden_layers`
tanh layers of `hidden` units and a final linear layer (`head`) with one output per joint. The
forward pass is split so the adaptive UKF can reuse it: `features(x, u)` gives the last hidden
activations, `head` maps them to the velocity increments, and `integrate(x, df)` applies the
Tustin/Euler update. The head is linear in its parameters,
so an estimator can evaluate many head parameter sets on shared features in one batched call.

A slide joint's position is a length, not an angle: it enters the net as `q / length_scale` (one
input instead of a sine and a cosine; a length has no period), so with h hinges and s slides the
inputs are `[sin theta_h (h), cos theta_h (h), q_s / length_scale (s), omega (n), u (m)]`
(`TustinConfig.angular`; None: every joint a hinge, the layout above). Its velocity (m/s) is scaled
by `omega_scale` like a hinge's and integrated by the same Tustin rule.

States and torques enter and leave in physical units (`x = [theta..., omega...]` `(B, 2n)`, rad and
rad/s; `u` `(B, m)`, N m, in the mechanism's actuator order); the normalisation lives inside the
model and is part of its config.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import torch
from torch import nn

from tnctl.aligned import aligned_groups, baddbmm
from tnctl.sim.errors import ConfigError
from tnctl.sim.limits import check_fits


@dataclass(frozen=True)
class TustinConfig:
    """Architecture and normalisation of a Tustin-Net.

    Attributes:
        n_dof: degrees of freedom n, the joints (2 for the double pendulum).
        hidden: units per hidden layer.
        hidden_layers: number of tanh hidden layers.
        dt: sampling time Ts, s.
        theta_scale: angle normalisation, rad (pi).
        omega_scale: velocity normalisation, rad/s (2 pi; `Kv = omega_scale / theta_scale`).
        torque_scale: torque normalisation per actuator, N m (the actuator limits; `n_u` values).
        n_u: actuators m, `1 <= n_u <= n_dof` (None: one per joint, as in configs saved before it existed;
            normalised to `n_dof` on construction, so `config.n_u` is always set afterwards).
        angular: per joint, whether its position is an angle (a hinge; `tnctl.sim.mechanism.Mechanism.angular`) or a
            length (a slide). None, or all True, is every joint a hinge: configs saved before it existed load so,
            and all-hinge configs are saved without it (byte for byte as before).
        length_scale: a slide's position normalisation, m (its input is `q / length_scale`): 1 m, the order of
            a track's half-length, so the input is O(1) like a sine.
    """

    n_dof: int = 2
    hidden: int = 100
    hidden_layers: int = 2
    dt: float = 0.01
    theta_scale: float = math.pi
    omega_scale: float = 2.0 * math.pi
    torque_scale: tuple[float, ...] = field(default=(1.5, 1.5))
    # Last, so that positional construction and the order of older saved configs stay as they were.
    n_u: int | None = None
    angular: tuple[bool, ...] | None = None
    length_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.n_dof < 1:
            raise ConfigError(f"TustinConfig.n_dof must be >= 1, got {self.n_dof}")
        check_angular(self, "TustinConfig")
        if self.n_u is None:
            object.__setattr__(self, "n_u", self.n_dof)
        if not 1 <= n_actuators(self) <= self.n_dof:
            raise ConfigError(f"TustinConfig.n_u must be in [1, n_dof = {self.n_dof}], got {self.n_u}")
        if self.hidden < 1 or self.hidden_layers < 1:
            raise ConfigError(f"TustinConfig.hidden and hidden_layers must be >= 1, got {self.hidden}, {self.hidden_layers}")
        weights = self.hidden * (self.n_inputs + (self.hidden_layers - 1) * self.hidden + self.n_dof)  # in, between, head
        check_fits(weights, 4, f"TustinConfig.hidden {self.hidden} in TustinConfig.hidden_layers {self.hidden_layers}", "float32 weights")
        if not (self.dt > 0 and self.theta_scale > 0 and self.omega_scale > 0):
            raise ConfigError("TustinConfig.dt, theta_scale and omega_scale must be > 0")
        if len(self.torque_scale) != self.n_u or min(self.torque_scale) <= 0:
            raise ConfigError(f"TustinConfig.torque_scale needs {self.n_u} values > 0 (one per actuator), got {self.torque_scale}")
        object.__setattr__(self, "torque_scale", tuple(float(v) for v in self.torque_scale))

    @property
    def kv(self) -> float:
        return self.omega_scale / self.theta_scale

    @property
    def n_inputs(self) -> int:
        # sin, cos per hinge, one scaled length per slide, omega per joint; u per actuator
        return position_inputs(self) + self.n_dof + n_actuators(self)

    def to_dict(self) -> dict:
        return config_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TustinConfig:
        return cls(**known_fields(cls, d))


class _Actuated(Protocol):
    """A model config with joints and (optionally recorded) actuators: `TustinConfig` and the baselines'."""

    @property
    def n_dof(self) -> int: ...

    @property
    def n_u(self) -> int | None: ...


class _Positioned(Protocol):
    """A model config that says which positions are angles: `TustinConfig` and the baselines'."""

    @property
    def n_dof(self) -> int: ...

    @property
    def angular(self) -> tuple[bool, ...] | None: ...

    @property
    def length_scale(self) -> float: ...


def check_angular(config: _Positioned, owner: str) -> None:
    """Normalise `angular` (None stays None: all hinges; an all-True mask becomes None, so an all-hinge config is
    one thing however it was written) and check it and `length_scale`; `owner` names the config in the error."""
    if config.angular is not None:
        mask = tuple(bool(a) for a in config.angular)
        if len(mask) != config.n_dof:
            raise ConfigError(
                f"{owner}.angular needs {config.n_dof} entries (one per joint: true for a hinge, false for a slide), got {len(mask)}"
            )
        object.__setattr__(config, "angular", None if all(mask) else mask)
    if not config.length_scale > 0:
        raise ConfigError(f"{owner}.length_scale must be > 0 m, got {config.length_scale}")
    object.__setattr__(config, "length_scale", float(config.length_scale))


def angular_mask(config: _Positioned) -> tuple[bool, ...]:
    """Per joint, whether its position is an angle (`(True,) * n` for `angular=None`)."""
    return (True,) * config.n_dof if config.angular is None else config.angular


def position_inputs(config: _Positioned) -> int:
    """How many net inputs the positions take: a sine and a cosine per hinge, one scaled length per slide."""
    mask = angular_mask(config)
    return 2 * sum(mask) + (len(mask) - sum(mask))


def config_dict(config: Any) -> dict:
    """A model config as saved: `torque_scale` a list; `angular` and `length_scale` only for a mechanism with
    slides (an all-hinge config is saved as before they existed)."""
    d = asdict(config)
    d["torque_scale"] = list(config.torque_scale)
    if d.get("angular") is None:
        d.pop("angular", None)
        d.pop("length_scale", None)
    else:
        d["angular"] = list(d["angular"])
    return d


def known_fields(cls: Any, d: dict) -> dict:
    """The saved config's fields `cls` knows, the tuples as tuples (JSON saves lists)."""
    known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
    for key in ("torque_scale", "angular"):
        if known.get(key) is not None:
            known[key] = tuple(known[key])
    return known


def position_features(theta: torch.Tensor, net: Any) -> torch.Tensor:
    """`[sin theta_h, cos theta_h, q_s / length_scale]` `(..., n) -> (..., 2h + s)`: what the positions give the net.

    `net` carries `_split` (`position_index`: the hinges' and slides' indices, None when every joint is a
    hinge) and `config`.
    """
    if net._split is None:
        return torch.cat([torch.sin(theta), torch.cos(theta)], dim=-1)
    hinges, slides = net._split
    h = theta[..., hinges]
    return torch.cat([torch.sin(h), torch.cos(h), theta[..., slides] * (1.0 / net.config.length_scale)], dim=-1)


def position_index(config: _Positioned) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The hinges' and the slides' joint indices (long tensors), or None when every joint is a hinge."""
    if config.angular is None:
        return None
    mask = config.angular
    return (
        torch.tensor([j for j, a in enumerate(mask) if a], dtype=torch.long),
        torch.tensor([j for j, a in enumerate(mask) if not a], dtype=torch.long),
    )


def n_actuators(config: _Actuated) -> int:
    """A config's actuator count m as an int (`n_u`; `None`, one per joint, is resolved in `__post_init__`)."""
    return config.n_dof if config.n_u is None else int(config.n_u)


def _inverse(scale: tuple[float, ...], dtype: torch.dtype, device: torch.device | None) -> torch.Tensor:
    """`1 / scale`, computed in float64 and rounded once to `dtype`."""
    return (1.0 / torch.tensor(scale, dtype=torch.float64, device=device)).to(dtype)


class TustinNet(nn.Module):
    """Batched Tustin-Net: `step(x[B, 2n], u[B, m]) -> x[B, 2n]` in physical units (the `Dynamics` interface)."""

    # A buffer (registered below): declared, since nn.Module's attribute lookup types it as `Tensor | Module`.
    inv_torque_scale: torch.Tensor

    def __init__(self, config: TustinConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or TustinConfig()
        self.n_dof = config.n_dof
        self.n_u = n_actuators(config)
        self.dt = config.dt
        self.angular = angular_mask(config)  # what the estimators read: which positions wrap
        self._split = position_index(config)
        layers: list[nn.Module] = []
        width = config.n_inputs
        for _ in range(config.hidden_layers):
            layers += [nn.Linear(width, config.hidden), nn.Tanh()]
            width = config.hidden
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(width, config.n_dof)
        # A small head: the untrained net predicts "velocity barely changes", a sane starting point.
        nn.init.normal_(self.head.weight, std=1e-3)
        nn.init.zeros_(self.head.bias)
        self.register_buffer("inv_torque_scale", _inverse(config.torque_scale, torch.float32, None), persistent=False)

    def _apply(self, fn, recurse: bool = True):
        # `.double()` on a float32 buffer would keep its float32 rounding of 1 / limit: rebuild it in the new dtype.
        super()._apply(fn, recurse)
        ref = self.head.weight
        self.inv_torque_scale = _inverse(self.config.torque_scale, ref.dtype, ref.device)
        return self

    # -- the pieces ----------------------------------------------------------------------------
    def features(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Last hidden activations, `(B, 2n), (B, m) -> (B, hidden)`."""
        return self.body(self._inputs(x, u))

    def features_groups(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """`(G, R, 2n), (G, R, m) -> (G, R, hidden)`: each group `g` as `features(x[g], u[g])` gives it, to the bit
        (a batched product of G products of R rows, each group on its own 64-byte boundary, `tnctl.aligned`: one
        product of G R rows would round otherwise, see `tnctl.models.adapted.AdaptedTN.step_groups`; R = 1 goes group
        by group)."""
        h = self._inputs(x, u)
        if x.shape[1] == 1:
            return torch.stack([self.body(hg) for hg in h])
        g = x.shape[0]
        for layer in self.body:
            if isinstance(layer, nn.Linear):  # F.linear's addmm(b, h, W.t()), batched: W.t()'s strides kept
                h = baddbmm(layer.bias, aligned_groups(h), layer.weight.t().expand(g, -1, -1))
            else:
                h = layer(h)
        return h

    def _inputs(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The body's inputs `(..., n_inputs)`: sin, cos per hinge (a slide's scaled length), scaled speeds and torques."""
        n = self.n_dof
        theta = x[..., :n]
        if self._split is None:  # every joint a hinge: one concatenation, as the shipped models always ran
            return torch.cat(
                [torch.sin(theta), torch.cos(theta), x[..., n:] * (1.0 / self.config.omega_scale), u * self.inv_torque_scale], dim=-1
            )
        omega_n = x[..., n:] * (1.0 / self.config.omega_scale)
        return torch.cat([position_features(theta, self), omega_n, u * self.inv_torque_scale], dim=-1)

    def integrate(self, x: torch.Tensor, domega_n: torch.Tensor) -> torch.Tensor:
        """Euler on the velocity, Tustin on the angle, from normalised increments `(B, n)`."""
        n = self.n_dof
        theta, omega = x[..., :n], x[..., n:]
        omega_next = omega + domega_n * self.config.omega_scale
        theta_next = theta + (0.5 * self.dt) * (omega_next + omega)
        return torch.cat([theta_next, omega_next], dim=-1)

    def increment(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """`f`: the normalised velocity increment, `(B, n)`."""
        return self.head(self.features(x, u))

    def increment_jacobian(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`f` and its Jacobian w.r.t. the state, by forward-mode differentiation written out.

        A handful of small matmuls instead of autograd's batched forward and backward (the EKF's
        hot path; docs/benchmarks.md has the timings).

        Args:
            x: `(B, 2n)` states; u: `(B, m)` torques.
        Returns:
            `(B, k)` the net's output and `(B, k, 2n)` its Jacobian (k = n outputs for the TN, 2n for the next-state MLP).
        """
        n = self.n_dof
        theta = x[..., :n]
        # (Linear, Tanh) pairs; nn.Sequential yields them as plain Modules, whose `weight` types as
        # `Tensor | Module`. Untyped here rather than cast: this is the EKF's per-step path.
        layers: list[Any] = list(self.body)
        first = layers[0]
        w = first.weight  # (H, 3n + m) all hinges: columns sin (n), cos (n), omega (n), u (m); u does not depend on x
        if self._split is None:
            s, c = torch.sin(theta), torch.cos(theta)
            inp = torch.cat([s, c, x[..., n:] * (1.0 / self.config.omega_scale), u * self.inv_torque_scale], dim=-1)
            # d(W inp)/d theta_j = W[:, j] cos theta_j - W[:, n + j] sin theta_j; d/d omega_j = W[:, 2n + j] / omega_scale
            dz = torch.cat(
                [
                    w[:, :n] * c[:, None, :] - w[:, n : 2 * n] * s[:, None, :],
                    (w[:, 2 * n : 3 * n] / self.config.omega_scale).expand(len(x), -1, -1),
                ],
                dim=-1,
            )  # (B, H, 2n)
        else:
            omega_n = x[..., n:] * (1.0 / self.config.omega_scale)
            inp = torch.cat([position_features(theta, self), omega_n, u * self.inv_torque_scale], dim=-1)
            hinges, slides = self._split
            nh, ns = len(hinges), len(slides)
            th = theta[..., hinges]
            s, c = torch.sin(th), torch.cos(th)
            # Columns sin (h), cos (h), q_s / L (s), omega (n), u (m): a hinge's derivative as above, a slide's
            # its column / L; then the position columns put back in joint order.
            dq = torch.cat(
                [
                    w[:, :nh] * c[:, None, :] - w[:, nh : 2 * nh] * s[:, None, :],
                    (w[:, 2 * nh : 2 * nh + ns] / self.config.length_scale).expand(len(x), -1, -1),
                ],
                dim=-1,
            )  # (B, H, n), hinges then slides
            order = torch.argsort(torch.cat([hinges, slides]))
            p = 2 * nh + ns
            dz = torch.cat([dq[..., order], (w[:, p : p + n] / self.config.omega_scale).expand(len(x), -1, -1)], dim=-1)  # (B, H, 2n)
        a = torch.tanh(first(inp))
        da = (1.0 - a * a)[..., None] * dz
        for lin in layers[2::2]:  # the remaining (Linear, Tanh) pairs
            a = torch.tanh(lin(a))
            da = (1.0 - a * a)[..., None] * (lin.weight @ da)
        return self.head(a), self.head.weight @ da

    def integrate_jacobian(self, x: torch.Tensor, d: torch.Tensor, dd_dx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`integrate(x, d)` and its Jacobian `(B, 2n, 2n)` given `d`'s Jacobian `dd_dx` `(B, n, 2n)`."""
        n = self.n_dof
        eye = torch.eye(2 * n, dtype=x.dtype, device=x.device)
        d_omega = eye[n:] + self.config.omega_scale * dd_dx  # (B, n, 2n)
        d_theta = eye[:n] + (0.5 * self.dt) * (d_omega + eye[n:])
        return self.integrate(x, d), torch.cat([d_theta, d_omega], dim=-2)

    def step_jacobian(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step and its Jacobian w.r.t. the state: `(B, 2n), (B, m) -> (B, 2n), (B, 2n, 2n)`."""
        return self.integrate_jacobian(x, *self.increment_jacobian(x, u))

    # -- the dynamics interface ----------------------------------------------------------------
    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One step, `(B, 2n), (B, m) -> (B, 2n)` (any leading batch shape)."""
        return self.integrate(x, self.increment(x, u))

    forward = step

    def rollout(self, x0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Open-loop prediction: `x0 (B, 2n)`, `u (B, T, m)` -> states `(B, T + 1, 2n)` including `x0`."""
        return open_loop(self.step, x0, u)

    # -- the adaptable part --------------------------------------------------------------------
    @property
    def head_parameters(self) -> torch.Tensor:
        """The last layer as one vector psi = [W.flatten() (row-major, n x hidden), b], length n (hidden + 1)."""
        return torch.cat([self.head.weight.reshape(-1), self.head.bias]).detach()

    def head_from_vector(self, psi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Split psi `(..., n (hidden + 1))` into W `(..., n, hidden)` and b `(..., n)`."""
        n, h = self.n_dof, self.config.hidden
        return psi[..., : n * h].reshape(*psi.shape[:-1], n, h), psi[..., n * h :]

    def step_with_head(self, x: torch.Tensor, u: torch.Tensor, psi: torch.Tensor) -> torch.Tensor:
        """One step with per-row head parameters psi `(B, n (hidden + 1))`: `(B, 2n), (B, m) -> (B, 2n)`."""
        w, b = self.head_from_vector(psi)
        df = torch.einsum("bh,bnh->bn", self.features(x, u), w) + b
        return self.integrate(x, df)

    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def open_loop(step: Any, x0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """`step` applied along torques `u (B, T, m)` from `x0 (B, 2n)`: states `(B, T + 1, 2n)` including `x0` (any model's
    `rollout`)."""
    xs = [x0]
    x = x0
    for k in range(u.shape[1]):
        x = step(x, u[:, k])
        xs.append(x)
    return torch.stack(xs, dim=1)


def initial_state(theta: torch.Tensor, dt: float) -> torch.Tensor:
    """The paper's rule: first measured angle and the forward-Euler velocity of the first two.

    Args:
        theta: measured angles `(..., T >= 2, n)`.
    Returns:
        `(..., 2n)`.
    """
    if theta.shape[-2] < 2:
        raise ValueError("the initial-state rule needs at least two measurements")
    return torch.cat([theta[..., 0, :], (theta[..., 1, :] - theta[..., 0, :]) / dt], dim=-1)
