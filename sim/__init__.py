"""PyBullet models (the leg, the hexapod) and the pure evaluation function."""

from sim.evaluate import evaluate, world_for
from sim.trajectory import ideal_path, path_fraction

__all__ = ["evaluate", "ideal_path", "path_fraction", "world_for"]
