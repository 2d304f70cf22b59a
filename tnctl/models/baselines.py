"""Baselines the Tustin-Net is measured against, on the same data, loss and budget.

- `NextStateMLP`: the TN's feed-forward net (same inputs, same 2 x 100 tanh body) predicting the
  normalised increment of the whole state, `x(k+1) = x(k) + scale * g(sin theta, cos theta, omega, u)`:
  no Tustin/Euler structure (the angle update does not know it integrates the velocity). It
  isolates what the structure buys; same state interface as the TN (`step`, `rollout`).
- `LSTMModel` and `ESNModel`: recurrent nets whose hidden state has no physical meaning. As a user
  would, they start from a zero hidden state and are warmed up on a short window of measured
  angles and applied torques (`warmup` steps, teacher forcing), then run free: each step they
  read the sine/cosine of their own last predicted angles (a slide's length scaled by `length_scale`
  instead, as in the TN) and the m torques (2n + m inputs on an all-hinge mechanism) and output
  the n angle increments (scaled like a velocity, `dt * omega_scale`). The ESN's reservoir is fixed and
  random (spectral radius below 1); only its linear readout is trained (ridge regression on
  teacher-forced one-step increments).

Sequence models share `predict(theta_past, u_past, u)`; state models are wrapped into the same
call by `tnctl.learning.evaluation` (they use the state at the start of the window and ignore the past).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import torch
from torch import nn

from tnctl.models.tustin import (
    TustinConfig,
    TustinNet,
    _inverse,
    angular_mask,
    check_angular,
    config_dict,
    known_fields,
    n_actuators,
    position_features,
    position_index,
    position_inputs,
)
from tnctl.sim.errors import ConfigError
from tnctl.sim.limits import check_fits


@dataclass(frozen=True)
class MLPConfig(TustinConfig):
    """Same fields as `TustinConfig`; the head outputs `2 n_dof` normalised state increments."""


class NextStateMLP(TustinNet):
    """`x(k+1) = x(k) + [theta_scale * g_theta, omega_scale * g_omega]`, g the TN's net with 2n outputs."""

    def __init__(self, config: MLPConfig | None = None) -> None:
        super().__init__(config or MLPConfig())
        self.head = nn.Linear(self.config.hidden, 2 * self.n_dof)
        nn.init.normal_(self.head.weight, std=1e-3)
        nn.init.zeros_(self.head.bias)

    def integrate(self, x: torch.Tensor, d_n: torch.Tensor) -> torch.Tensor:
        """Add the normalised increments `(B, 2n)` in physical units."""
        n = self.n_dof
        return torch.cat([x[..., :n] + d_n[..., :n] * self.config.theta_scale, x[..., n:] + d_n[..., n:] * self.config.omega_scale], -1)

    def integrate_jacobian(self, x: torch.Tensor, d: torch.Tensor, dd_dx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`integrate(x, d)` and its Jacobian `(B, 2n, 2n)` given `d`'s Jacobian `dd_dx` `(B, 2n, 2n)`."""
        n = self.n_dof
        scale = torch.tensor([self.config.theta_scale] * n + [self.config.omega_scale] * n, dtype=x.dtype, device=x.device)
        return self.integrate(x, d), torch.eye(2 * n, dtype=x.dtype, device=x.device) + scale[:, None] * dd_dx

    def step_with_head(self, x: torch.Tensor, u: torch.Tensor, psi: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError("the next-state MLP baseline has no Tustin head to adapt")


def _check_common(cfg: LSTMConfig | ESNConfig, name: str) -> None:
    if cfg.n_dof < 1 or cfg.hidden < 1 or cfg.warmup < 1:
        raise ConfigError(f"{name}: n_dof, hidden and warmup must be >= 1, got {cfg.n_dof}, {cfg.hidden}, {cfg.warmup}")
    gates = 4 if isinstance(cfg, LSTMConfig) else 1  # an LSTM's four gates; the ESN's one reservoir matrix
    check_fits(gates * cfg.hidden * (cfg.hidden + 4 * cfg.n_dof), 4, f"{name}.hidden {cfg.hidden}", "float32 weights")
    if cfg.n_u is None:  # configs saved before `n_u` existed: one actuator per joint
        object.__setattr__(cfg, "n_u", cfg.n_dof)
    if not 1 <= n_actuators(cfg) <= cfg.n_dof:
        raise ConfigError(f"{name}.n_u must be in [1, n_dof = {cfg.n_dof}], got {cfg.n_u}")
    if not (cfg.dt > 0 and cfg.omega_scale > 0):
        raise ConfigError(f"{name}: dt and omega_scale must be > 0")
    if len(cfg.torque_scale) != cfg.n_u or min(cfg.torque_scale) <= 0:
        raise ConfigError(f"{name}.torque_scale needs {cfg.n_u} values > 0 (one per actuator), got {cfg.torque_scale}")
    object.__setattr__(cfg, "torque_scale", tuple(float(v) for v in cfg.torque_scale))
    check_angular(cfg, name)


_Config = TypeVar("_Config", "LSTMConfig", "ESNConfig")


def _from_dict(cls: type[_Config], d: dict[str, Any]) -> _Config:
    return cls(**known_fields(cls, d))


@dataclass(frozen=True)
class LSTMConfig:
    """An LSTM over `[sin theta (n), cos theta (n), u / torque_scale (m)]` with a linear angle-increment output.

    Attributes:
        n_dof: degrees of freedom n.
        hidden: LSTM units.
        warmup: measured steps fed (teacher-forced) from a zero hidden state before predicting.
        dt: sampling time, s.
        omega_scale: output scale: the angle increment is `dt * omega_scale * out`, rad.
        torque_scale: torque normalisation per actuator, N m (`n_u` values).
        n_u: actuators m <= n (None: one per joint, as in older configs; resolved on construction).
        angular, length_scale: which positions are angles and a slide's normalisation, m (as in `TustinConfig`).
    """

    n_dof: int = 2
    hidden: int = 100
    warmup: int = 10
    dt: float = 0.01
    omega_scale: float = 2.0 * math.pi
    torque_scale: tuple[float, ...] = field(default=(1.5, 1.5))
    n_u: int | None = None  # last, as in `TustinConfig`
    angular: tuple[bool, ...] | None = None
    length_scale: float = 1.0

    def __post_init__(self) -> None:
        _check_common(self, "LSTMConfig")

    def to_dict(self) -> dict:
        return config_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> LSTMConfig:
        return _from_dict(cls, d)


@dataclass(frozen=True)
class ESNConfig:
    """A leaky echo state network with output feedback and a trained linear readout.

    Attributes:
        n_dof: degrees of freedom.
        hidden: reservoir units.
        warmup: measured steps fed (teacher-forced) from a zero reservoir state before predicting.
        spectral_radius: of the recurrent matrix (< 1 for the echo state property).
        input_scale: scale of the input weights.
        leak: leak rate in (0, 1].
        density: fraction of non-zero recurrent weights.
        seed: seed of the random reservoir (the weights are saved too).
        dt, omega_scale, torque_scale, n_u, angular, length_scale: as for the LSTM.
    """

    n_dof: int = 2
    hidden: int = 400
    warmup: int = 10
    spectral_radius: float = 0.9
    input_scale: float = 0.5
    leak: float = 0.5
    density: float = 0.1
    seed: int = 0
    dt: float = 0.01
    omega_scale: float = 2.0 * math.pi
    torque_scale: tuple[float, ...] = field(default=(1.5, 1.5))
    n_u: int | None = None  # last, as in `TustinConfig`
    angular: tuple[bool, ...] | None = None
    length_scale: float = 1.0

    def __post_init__(self) -> None:
        _check_common(self, "ESNConfig")
        if not (0 < self.leak <= 1 and 0 < self.density <= 1 and self.spectral_radius > 0 and self.input_scale > 0):
            raise ConfigError("ESNConfig: need 0 < leak <= 1, 0 < density <= 1, spectral_radius > 0, input_scale > 0")

    def to_dict(self) -> dict:
        return config_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ESNConfig:
        return _from_dict(cls, d)


#: A sequence model's hidden state (the LSTM's `(h, c)`, the ESN's reservoir).
_Hidden = TypeVar("_Hidden")


class _SequenceModel(nn.Module, Generic[_Hidden]):
    """Warm-up then free run; subclasses define `init_hidden`, `cell(z, h) -> h` and `readout(h, z)`."""

    config: LSTMConfig | ESNConfig
    # A buffer (registered below): declared, since nn.Module's attribute lookup types it as `Tensor | Module`.
    inv_torque_scale: torch.Tensor

    def __init__(self, config: LSTMConfig | ESNConfig) -> None:
        super().__init__()
        self.config = config
        self.n_dof = config.n_dof
        self.n_u = n_actuators(config)
        self.dt = config.dt
        self.warmup = config.warmup
        self.angular = angular_mask(config)
        self._split = position_index(config)
        self.register_buffer("inv_torque_scale", _inverse(config.torque_scale, torch.float32, None), persistent=False)

    def _apply(self, fn, recurse: bool = True):
        super()._apply(fn, recurse)  # rebuild 1 / limit in the new dtype (see TustinNet._apply)
        ref = next(self.parameters())
        self.inv_torque_scale = _inverse(self.config.torque_scale, ref.dtype, ref.device)
        return self

    def init_hidden(self, b: int, ref: torch.Tensor) -> _Hidden:
        """The zero hidden state of a batch of `b` (dtype and device of `ref`)."""
        raise NotImplementedError

    def cell(self, z: torch.Tensor, h: _Hidden) -> _Hidden:
        """The next hidden state from inputs `z` `(B, 2n + m)`."""
        raise NotImplementedError

    def readout(self, h: _Hidden, z: torch.Tensor) -> torch.Tensor:
        """The normalised angle increment `(B, n)`."""
        raise NotImplementedError

    def inputs(self, theta: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """`theta (B, n), u (B, m) -> (B, 2h + s + m)`: sin, cos of the angles (a slide's length / length_scale)
        and the normalised torques (2n + m on an all-hinge mechanism)."""
        return torch.cat([position_features(theta, self), u * self.inv_torque_scale], dim=-1)

    def predict(self, theta_past: torch.Tensor, u_past: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Angles after each future torque.

        Args:
            theta_past: `(B, W + 1, n)` angles up to and including the window start (the last `warmup + 1` are used).
            u_past: `(B, W, m)` torques between them.
            u: `(B, T, m)` torques to apply from the window start.
        Returns:
            `(B, T, n)` predicted angles at steps 1..T.
        """
        w = self.warmup
        if theta_past.shape[1] < w + 1 or u_past.shape[1] < w:
            raise ValueError(f"{type(self).__name__} needs {w + 1} past angles and {w} past torques")
        theta_past, u_past = theta_past[:, -(w + 1) :], u_past[:, -w:]
        h = self.init_hidden(theta_past.shape[0], theta_past)
        for k in range(w):
            h = self.cell(self.inputs(theta_past[:, k], u_past[:, k]), h)
        theta = theta_past[:, -1]
        out = []
        scale = self.dt * self.config.omega_scale
        for k in range(u.shape[1]):
            z = self.inputs(theta, u[:, k])
            h = self.cell(z, h)
            theta = theta + scale * self.readout(h, z)
            out.append(theta)
        return torch.stack(out, dim=1)

    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


class LSTMModel(_SequenceModel[tuple[torch.Tensor, torch.Tensor]]):
    config: LSTMConfig

    def __init__(self, config: LSTMConfig | None = None) -> None:
        super().__init__(config or LSTMConfig())
        n, h = self.n_dof, self.config.hidden
        self.lstm = nn.LSTMCell(position_inputs(self.config) + self.n_u, h)
        self.out = nn.Linear(h, n)
        nn.init.normal_(self.out.weight, std=1e-3)
        nn.init.zeros_(self.out.bias)

    def init_hidden(self, b: int, ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = ref.new_zeros(b, self.config.hidden)
        return (z, z)

    def cell(self, z: torch.Tensor, h: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        return self.lstm(z, h)

    def readout(self, h: tuple[torch.Tensor, torch.Tensor], z: torch.Tensor) -> torch.Tensor:
        return self.out(h[0])


class ESNModel(_SequenceModel[torch.Tensor]):
    """Reservoir `h' = (1 - a) h + a tanh(W_in [z, 1] + W h)`, readout `W_out [h', z, 1]`."""

    config: ESNConfig
    # Buffers (registered below), declared as for `inv_torque_scale`.
    w_in: torch.Tensor
    w_res: torch.Tensor

    def __init__(self, config: ESNConfig | None = None) -> None:
        super().__init__(config or ESNConfig())
        cfg = self.config
        n, r = self.n_dof, cfg.hidden
        n_z = position_inputs(cfg) + self.n_u  # the inputs z (2n + m on an all-hinge mechanism)
        g = torch.Generator().manual_seed(cfg.seed)
        w_in = (torch.rand(r, n_z + 1, generator=g, dtype=torch.float64) * 2 - 1) * cfg.input_scale
        w = torch.rand(r, r, generator=g, dtype=torch.float64) * 2 - 1
        w = w * (torch.rand(r, r, generator=g, dtype=torch.float64) < cfg.density)
        radius = torch.linalg.eigvals(w).abs().max().real
        w = w * (cfg.spectral_radius / radius)
        self.register_buffer("w_in", w_in.float())
        self.register_buffer("w_res", w.float())
        self.readout_layer = nn.Linear(r + n_z + 1, n, bias=False)
        nn.init.zeros_(self.readout_layer.weight)

    def init_hidden(self, b: int, ref: torch.Tensor) -> torch.Tensor:
        return ref.new_zeros(b, self.config.hidden)

    def cell(self, z: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        z1 = torch.cat([z, torch.ones_like(z[:, :1])], dim=-1)
        a = self.config.leak
        return (1 - a) * h + a * torch.tanh(z1 @ self.w_in.T + h @ self.w_res.T)

    def regressors(self, h: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return torch.cat([h, z, torch.ones_like(z[:, :1])], dim=-1)

    def readout(self, h: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.readout_layer(self.regressors(h, z))

    @torch.no_grad()
    def teacher_forced_regressors(self, theta: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Readout regressors along measured sequences: `theta (B, T+1, n)`, `u (B, T, m)` -> `(B, T, R + 2n + m + 1)`.

        Row k is what the readout sees when predicting `theta[k+1]` from `theta[k]`.
        """
        h = self.init_hidden(theta.shape[0], theta[:, 0])
        rows = []
        for k in range(u.shape[1]):
            z = self.inputs(theta[:, k], u[:, k])
            h = self.cell(z, h)
            rows.append(self.regressors(h, z))
        return torch.stack(rows, dim=1)
