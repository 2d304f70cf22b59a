"""tnctl: Tustin-Net learning, estimation and adaptive MPC for the double pendulum, and its CLI."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless: never ask for a display

__version__ = "0.1.0"
