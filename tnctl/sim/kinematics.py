"""Where the bodies are: forward kinematics of a mechanism's joint positions, for drawing it.

A chain (every body has at most one child, as in the shipped mechanisms) is drawn as one line strip
through the body origins, ending at the last body's sites (the double pendulum's `tip`); any other
tree as one segment per parent-child pair and per body-site pair.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np

from tnctl.sim.mechanism import Mechanism


class Skeleton:
    """Points to draw a mechanism at given joint positions.

    Args:
        model: the compiled model (copied: its data are this object's own).
        mechanism: its joints (the positions' order).
    """

    def __init__(self, model: mujoco.MjModel, mechanism: Mechanism) -> None:
        self.model = copy.copy(model)
        self.data = mujoco.MjData(self.model)
        self.qadr = mechanism.qpos_adr
        parents = [int(p) for p in self.model.body_parentid]
        children: dict[int, list[int]] = {b: [] for b in range(self.model.nbody)}
        for b in range(1, self.model.nbody):
            children[parents[b]].append(b)
        sites: dict[int, list[int]] = {b: [] for b in range(self.model.nbody)}
        for s in range(self.model.nsite):
            sites[int(self.model.site_bodyid[s])].append(s)
        moving = [b for b in range(1, self.model.nbody) if self.model.body_weldid[b] != 0]
        self.is_chain = all(len(children[b]) <= 1 for b in moving) and len(children[0]) == 1
        if self.is_chain:
            chain = [children[0][0]]
            while children[chain[-1]]:
                chain.append(children[chain[-1]][0])
            self._chain = chain
            self._chain_sites = sites[chain[-1]]
        else:
            self._segments = [("body", parents[b], b) for b in moving] + [("site", b, s) for b in moving for s in sites[b]]

    @property
    def n_points(self) -> int:
        return len(self._chain) + len(self._chain_sites) if self.is_chain else 2 * len(self._segments)

    def _pose(self, q: np.ndarray) -> np.ndarray:
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        if self.is_chain:
            return np.concatenate([self.data.xpos[self._chain], self.data.site_xpos[self._chain_sites]])
        ends = []
        for kind, a, b in self._segments:
            ends += [self.data.xpos[a], self.data.xpos[b] if kind == "body" else self.data.site_xpos[b]]
        return np.array(ends)

    def points(self, q: np.ndarray) -> np.ndarray:
        """World points `(..., P, 3)` from joint positions `(..., n)`: a chain's strip, or `P/2` segments' ends."""
        q = np.asarray(q, dtype=float)
        flat = q.reshape(-1, q.shape[-1])
        out = np.empty((len(flat), self.n_points, 3))
        for i, row in enumerate(flat):
            out[i] = self._pose(row)
        return out.reshape(*q.shape[:-1], self.n_points, 3)

    def strips(self, q: np.ndarray) -> np.ndarray:
        """`points` as line strips: `(..., 1, P, 3)` for a chain, `(..., S, 2, 3)` segments otherwise."""
        p = self.points(q)
        return p[..., None, :, :] if self.is_chain else p.reshape(*p.shape[:-2], -1, 2, 3)
