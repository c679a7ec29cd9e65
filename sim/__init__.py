"""PyBullet models (the leg, the hexapod) and the pure evaluation function."""

from sim.evaluate import evaluate, world_for

__all__ = ["evaluate", "world_for"]
