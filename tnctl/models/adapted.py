"""The Tustin-Net as the MPC and the estimators predict with it: one flat chain of tensor ops, its head
parameters psi in one preallocated tensor that adaptation overwrites in place."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from tnctl.aligned import baddbmm
from tnctl.models.tustin import TustinNet
from tnctl.sim.errors import ConfigError


class AdaptedTN:
    """A Tustin-Net whose head parameters psi live in one preallocated tensor, overwritten in place.

    The adaptive UKF estimates psi every step; `set_psi` copies it in without rebuilding
    anything, and every later `step` (the MPC's rollouts) predicts with it. The hidden layers are a
    snapshot of the net's (taken at construction); the last linear layer is `W(psi) h + b(psi)`,
    shared by all rows. With the net's own head it is the net (checked at construction).

    `step` is the net's forward pass written as one flat chain of tensor ops on 2-D batches: the
    input normalisation folded into the first layer's weights, no module dispatch. It is faster
    than `TustinNet.step` at the MPC's batch sizes (docs/benchmarks.md, `tools/bench_control.py`).

    Args:
        tn: the trained net (float64).
        psi: initial head parameters `(n (hidden + 1),)` (default: the net's own head).
    Raises:
        ConfigError: psi of the wrong size, or a net whose body is not `hidden_layers` x (Linear, Tanh).
    """

    def __init__(self, tn: TustinNet, psi: torch.Tensor | None = None) -> None:
        self.tn = tn
        self.n_dof = n = tn.n_dof
        self.n_u = tn.n_u
        self.dt = tn.dt
        self.angular = tn.angular  # which positions wrap (the estimators read it)
        # A net with slides: the hinges' and slides' joint indices, and the order that puts [hinges, slides] back.
        self._split = tn._split
        self._order = None if self._split is None else torch.argsort(torch.cat(list(self._split)))
        dtype = next(tn.parameters()).dtype
        self.psi = tn.head_parameters.to(dtype).clone() if psi is None else torch.as_tensor(psi, dtype=dtype).clone()
        if self.psi.shape != tn.head_parameters.shape:
            raise ConfigError(f"psi must have {tn.head_parameters.numel()} entries, got {tuple(self.psi.shape)}")
        self._w, self._b = tn.head_from_vector(self.psi)  # views into psi: set_psi updates them
        self._wt = self._w.T
        mods = list(tn.body)
        if len(mods) % 2 or not all(
            isinstance(a, nn.Linear) and isinstance(b, nn.Tanh) for a, b in zip(mods[::2], mods[1::2], strict=True)
        ):
            raise ConfigError("AdaptedTN needs a Tustin-Net body of (Linear, Tanh) layers")
        linears = [m for m in mods[::2] if isinstance(m, nn.Linear)]  # all of them (checked above), typed as such
        with torch.no_grad():
            cfg = tn.config
            nh = n if self._split is None else len(self._split[0])
            ns = n - nh
            # The position inputs: sin, cos per hinge (unscaled), a slide's length / length_scale (folded in here).
            scale = torch.cat(
                [
                    torch.ones(2 * nh, dtype=dtype),
                    torch.full((ns,), 1.0 / cfg.length_scale, dtype=dtype),
                    torch.full((n,), 1.0 / cfg.omega_scale, dtype=dtype),
                    tn.inv_torque_scale.to(dtype),
                ]
            )
            first = linears[0]
            self._layers = [((first.weight * scale).T.contiguous(), first.bias.detach().clone())]
            self._layers += [(lin.weight.detach().T.contiguous(), lin.bias.detach().clone()) for lin in linears[1:]]
            # for step_jacobian: the first layer's sin / cos / omega columns, and the later layers untransposed
            w0 = self._layers[0][0].T  # (H, 2h + s + n + m), slide and omega columns already scaled
            p = 2 * nh + ns
            self._w_sin, self._w_cos, self._w_slide, self._w_omega = (
                w0[:, :nh].contiguous(),
                w0[:, nh : 2 * nh].contiguous(),
                w0[:, 2 * nh : p].contiguous(),
                w0[:, p : p + n].contiguous(),
            )
            self._w_later = [lin.weight.detach().clone() for lin in linears[1:]]
        self._omega_scale, self._half_dt = cfg.omega_scale, 0.5 * cfg.dt
        # A residual model (`tnctl.models.residual.ResidualTN`) adds its rigid-body model's increment.
        self._prior = getattr(tn, "prior_increment", None)
        self._prior_jacobian = getattr(tn, "prior_jacobian", None)
        self._check()

    def _check(self) -> None:
        """Equal to the net's own step (with the net's head), else the net is not the architecture assumed here."""
        gen = torch.Generator().manual_seed(0)
        n = self.n_dof
        x = torch.randn(8, 2 * n, generator=gen, dtype=self.psi.dtype)
        u = torch.randn(8, self.n_u, generator=gen, dtype=self.psi.dtype)
        with torch.no_grad():
            ref = self.tn.step_with_head(x, u, self.psi.expand(8, -1))
            err = float((self.step(x, u) - ref).abs().max())
        if not err < 1e-9:
            raise ConfigError(f"AdaptedTN's fast step differs from the Tustin-Net's by {err:.3g}: unsupported architecture")

    def set_psi(self, psi: torch.Tensor | np.ndarray) -> None:
        """Copy new head parameters `(n (hidden + 1),)` into place."""
        with torch.no_grad():
            self.psi.copy_(torch.as_tensor(psi, dtype=self.psi.dtype))

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """`(B, 2n), (B, m) -> (B, 2n)` with the current psi (2-D batches)."""
        n = self.n_dof
        theta, omega = x[:, :n], x[:, n:]
        if self._split is None:
            h = torch.cat([torch.sin(theta), torch.cos(theta), omega, u], dim=1)
        else:
            hinges, slides = self._split
            th = theta[:, hinges]
            h = torch.cat([torch.sin(th), torch.cos(th), theta[:, slides], omega, u], dim=1)
        for w, b in self._layers:
            h = torch.tanh(torch.addmm(b, h, w))
        inc = torch.addmm(self._b, h, self._wt)
        if self._prior is not None:  # a residual model: the rigid-body model's increment under the net's
            inc = inc + self._prior(x, u)
        omega_next = omega + self._omega_scale * inc
        return torch.cat([theta + self._half_dt * (omega_next + omega), omega_next], dim=1)

    def step_groups(self, x: torch.Tensor, u: torch.Tensor, heads: Sequence[AdaptedTN] | None = None) -> torch.Tensor:
        """`(G, R, 2n), (G, R, m) -> (G, R, 2n)`: each group `g` as `step(x[g], u[g])` gives it (or, with `heads`,
        `heads[g].step(x[g], u[g])`: fast paths of this net with heads of their own, an adaptive MPC's each), to the
        bit.

        A matrix product's rounding depends on its row count (MKL picks its kernel by the shape), so the rows of G
        episodes stacked into one `step` would differ from their own calls in the last bits; a batched product of G
        products of R rows each does not (for R >= 2: a one-row product takes another kernel, so those groups go one
        by one, as do products too small for MKL's batched kernel, `tnctl.aligned.baddbmm`). This is what a lockstep
        batch of episodes predicts with (`tnctl.estimation.batch`)."""
        n, g = self.n_dof, x.shape[0]
        if x.shape[1] == 1:
            own = heads if heads is not None else [self] * g
            return torch.stack([a.step(x[i], u[i]) for i, a in enumerate(own)])
        theta, omega = x[..., :n], x[..., n:]
        if self._split is None:
            h = torch.cat([torch.sin(theta), torch.cos(theta), omega, u], dim=-1)
        else:
            hinges, slides = self._split
            th = theta[..., hinges]
            h = torch.cat([torch.sin(th), torch.cos(th), theta[..., slides], omega, u], dim=-1)
        for w, b in self._layers:
            h = torch.tanh(baddbmm(b, h, w.expand(g, -1, -1)))
        if heads is None:
            inc = baddbmm(self._b, h, self._wt.expand(g, -1, -1))
        else:  # each its head, transposed as `step`'s own (a contiguous copy would take another kernel)
            w = torch.stack([a._w for a in heads]).mT
            inc = baddbmm(torch.stack([a._b for a in heads])[:, None, :], h, w)
        if self._prior is not None:  # the rigid-body increment is row by row: the stacked rows give each one's bits
            inc = inc + self._prior(x.reshape(-1, 2 * n), u.reshape(-1, u.shape[-1])).reshape(inc.shape)
        omega_next = omega + self._omega_scale * inc
        return torch.cat([theta + self._half_dt * (omega_next + omega), omega_next], dim=-1)

    def step_jacobian(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`step` and its Jacobian w.r.t. the state, `(B, 2n), (B, m) -> (B, 2n), (B, 2n, 2n)` (the EKF's `F`).

        Forward-mode differentiation written out: the first layer's Jacobian is its sin and cos columns
        scaled by cos and -sin of the angles (and its omega columns), then each tanh layer multiplies by
        `(1 - h^2) W`. About half of autograd's cost at batch 1.
        """
        n = self.n_dof
        theta = x[:, :n]
        if self._split is None or self._order is None:
            s, c = torch.sin(theta), torch.cos(theta)
            h = torch.tanh(torch.addmm(self._layers[0][1], torch.cat([s, c, x[:, n:], u], dim=1), self._layers[0][0]))
            dz = torch.cat([self._w_sin * c[:, None, :] - self._w_cos * s[:, None, :], self._w_omega.expand(len(x), -1, -1)], dim=2)
        else:  # a slide's column is constant (its length enters linearly); positions back in joint order
            hinges, slides = self._split
            th = theta[:, hinges]
            s, c = torch.sin(th), torch.cos(th)
            inp = torch.cat([s, c, theta[:, slides], x[:, n:], u], dim=1)
            h = torch.tanh(torch.addmm(self._layers[0][1], inp, self._layers[0][0]))
            dq = torch.cat([self._w_sin * c[:, None, :] - self._w_cos * s[:, None, :], self._w_slide.expand(len(x), -1, -1)], dim=2)
            dz = torch.cat([dq[:, :, self._order], self._w_omega.expand(len(x), -1, -1)], dim=2)
        dh = (1.0 - h * h)[:, :, None] * dz  # (B, H, 2n)
        for (w, b), w_untransposed in zip(self._layers[1:], self._w_later, strict=True):
            h = torch.tanh(torch.addmm(b, h, w))
            dh = (1.0 - h * h)[:, :, None] * (w_untransposed @ dh)
        inc, dinc = torch.addmm(self._b, h, self._wt), self._w @ dh
        if self._prior_jacobian is not None:
            g, dg = self._prior_jacobian(x, u)
            inc, dinc = inc + g, dinc + dg
        return self.tn.integrate_jacobian(x, inc, dinc)
