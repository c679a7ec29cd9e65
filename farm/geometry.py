"""Robot dimensions without PyBullet: what the URDF builders (sim/) and the 3D replay (record/)
both need, so that the coordinator and the recorder never load the simulator."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from farm.task import HexapodSpec, LegSpec


@dataclass(frozen=True)
class LegGeometry:
    """The dimensions one physical copy of the leg was built with (nominal, or varied by tolerance)."""

    coxa_length: float
    femur_length: float
    tibia_length: float
    coxa_mass: float
    femur_mass: float
    tibia_mass: float
    radius: float

    @classmethod
    def nominal(cls, spec: LegSpec) -> LegGeometry:
        return cls(
            spec.coxa_length,
            spec.femur_length,
            spec.tibia_length,
            spec.coxa_mass,
            spec.femur_mass,
            spec.tibia_mass,
            spec.radius,
        )


def rest_tcp(leg: LegSpec) -> npt.NDArray[np.float64]:
    """The TCP of the hanging leg (zero angles), from the geometry of sim/urdf.py alone; PyBullet
    reports the same to float32 precision (tests/test_reference.py)."""
    return np.array([leg.coxa_length, 0.0, leg.mount_height - leg.femur_length - leg.tibia_length])


def standing_height(spec: HexapodSpec) -> float:
    """Where the walker's body starts: its longest leg's reach above the ground, and 5 mm to spare."""
    return max(leg.femur_length + leg.tibia_length for leg in fuzzy_legs(spec)) + spec.leg.radius + 0.005


# Three legs a side, coxae pointing outwards (+x on the right, -x on the left).
MOUNTS_Y = (0.14, 0.0, -0.14)


def fuzzy_legs(spec: HexapodSpec) -> list[LegGeometry]:
    """The six leg copies of the robot ``spec.robot_seed``; each dimension within +-tolerance."""
    rng = np.random.default_rng(spec.robot_seed)
    nominal = LegGeometry.nominal(spec.leg)
    fields = ("coxa_length", "femur_length", "tibia_length", "coxa_mass", "femur_mass", "tibia_mass")
    legs = []
    for _ in range(6):
        factors = rng.uniform(1 - spec.tolerance, 1 + spec.tolerance, size=len(fields))
        varied = {f: getattr(nominal, f) * float(k) for f, k in zip(fields, factors, strict=True)}
        legs.append(LegGeometry(radius=nominal.radius, **varied))
    return legs
