"""The plant: MJCF model + overrides, MuJoCo stepping, the analytic Lagrangian model, LQR, episodes.

The lowest layer: it imports nothing of the rest of tnctl. `tnctl/__init__.py`, which runs
first, sets MUJOCO_GL (headless) and the BLAS threads before numpy loads.
"""
