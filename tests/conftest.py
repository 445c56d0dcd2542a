"""Shared pytest setup."""

import os

# Offscreen rendering for the sim tests (mujoco reads this when first imported).
os.environ.setdefault("MUJOCO_GL", "egl")
