"""tnctl: Tustin-Net learning, estimation and adaptive MPC for the double pendulum, and its CLI."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless: never ask for a display
# numpy's OpenBLAS only ever sees matrices of a few rows here; its helper threads gain nothing and
# spin on a second core, slowing parallel episodes (docs/benchmarks.md, "Sweeps"). It must be set
# before numpy is first imported; torch's own threads are not affected.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"  # the one version source (pyproject.toml reads it)
