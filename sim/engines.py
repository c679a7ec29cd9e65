"""The physics engines this process can run. PyBullet is always there (the default engine, a hard
dependency); MuJoCo is imported on first use, so that a worker without it still serves PyBullet runs and
refuses MuJoCo tasks with a message that says what is missing (worker/worker.py)."""

from __future__ import annotations

import functools
from types import ModuleType

from farm.task import PhysicsEngine

__all__ = ["EngineUnavailable", "missing_engine", "mujoco_module", "mujoco_walk_module"]


class EngineUnavailable(RuntimeError):
    """The task's engine cannot be imported in this process."""


@functools.cache
def _mujoco_problem() -> str | None:
    try:
        import mujoco  # noqa: F401
        from mujoco import rollout  # noqa: F401
    except ImportError as exc:
        return f"this process has no MuJoCo ({exc}); `pip install mujoco` adds it"
    return None


def missing_engine(engine: PhysicsEngine) -> str | None:
    """Why ``engine`` cannot run here, or None when it can."""
    return _mujoco_problem() if engine is PhysicsEngine.MUJOCO else None


def mujoco_module() -> ModuleType:
    """sim.mujoco_leg, or :class:`EngineUnavailable` naming what is missing."""
    problem = _mujoco_problem()
    if problem is not None:
        raise EngineUnavailable(problem)
    import sim.mujoco_leg

    return sim.mujoco_leg


def mujoco_walk_module() -> ModuleType:
    """sim.mujoco_walk, or :class:`EngineUnavailable`."""
    mujoco_module()
    import sim.mujoco_walk

    return sim.mujoco_walk
