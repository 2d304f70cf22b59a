"""The plant: MJCF model + overrides, MuJoCo stepping, the analytic Lagrangian model, LQR, episodes."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless: never ask for a display
