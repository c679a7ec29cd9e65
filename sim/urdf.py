"""URDF text for the leg and the hexapod, generated from their specs (so that fuzzy copies are cheap)."""

from __future__ import annotations

from farm.geometry import LegGeometry
from farm.task import LegSpec


def _inertial(mass: float, radius: float, length: float, xyz: str, rpy: str = "0 0 0") -> str:
    # Solid cylinder along its local z: the capsules are thin, the caps change little.
    ixx = mass * (3 * radius**2 + length**2) / 12
    izz = mass * radius**2 / 2
    return (
        f'<inertial><origin xyz="{xyz}" rpy="{rpy}"/><mass value="{mass!r}"/>'
        f'<inertia ixx="{ixx!r}" iyy="{ixx!r}" izz="{izz!r}" ixy="0" ixz="0" iyz="0"/></inertial>'
    )


def _capsule(radius: float, length: float, xyz: str, rpy: str = "0 0 0") -> str:
    geom = f'<geometry><capsule radius="{radius!r}" length="{length!r}"/></geometry>'
    origin = f'<origin xyz="{xyz}" rpy="{rpy}"/>'
    return f"<visual>{origin}{geom}</visual><collision>{origin}{geom}</collision>"


def leg_links(
    prefix: str, parent: str, mount_xyz: str, mount_yaw: float, g: LegGeometry, spec: LegSpec
) -> str:
    """Links and joints of one leg, attached to ``parent`` at ``mount_xyz`` turned by ``mount_yaw``."""
    lo, hi, eff = spec.joint_lower, spec.joint_upper, spec.max_force
    damping = spec.joint_damping
    along_x = f"0 {1.5707963267948966!r} 0"  # capsules lie along their z axis; the coxa points along x

    def link(name: str, mass: float, radius: float, length: float, centre: str, rpy: str = "0 0 0") -> str:
        body = _inertial(mass, radius, length, centre, rpy) + _capsule(radius, length, centre, rpy)
        return f'<link name="{prefix}{name}">{body}</link>'

    coxa = link("coxa", g.coxa_mass, g.radius, g.coxa_length, f"{g.coxa_length / 2!r} 0 0", along_x)
    femur = link("femur", g.femur_mass, g.radius, g.femur_length, f"0 0 {-g.femur_length / 2!r}")
    tibia = link("tibia", g.tibia_mass, g.radius * 0.8, g.tibia_length, f"0 0 {-g.tibia_length / 2!r}")
    foot = (
        f'<link name="{prefix}tcp"><inertial><origin xyz="0 0 0"/><mass value="0.001"/>'
        '<inertia ixx="1e-7" iyy="1e-7" izz="1e-7" ixy="0" ixz="0" iyz="0"/></inertial></link>'
    )

    def joint(name: str, i: int, par: str, child: str, xyz: str, axis: str, rpy: str = "0 0 0") -> str:
        return (
            f'<joint name="{prefix}{name}" type="revolute"><parent link="{par}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>'
            f'<limit lower="{lo[i]!r}" upper="{hi[i]!r}" effort="{eff[i]!r}" velocity="100"/>'
            f'<dynamics damping="{damping!r}" friction="0"/></joint>'
        )

    return "".join(
        [
            coxa,
            femur,
            tibia,
            foot,
            joint("hip_yaw", 0, parent, f"{prefix}coxa", mount_xyz, "0 0 1", f"0 0 {mount_yaw!r}"),
            joint("hip_pitch", 1, f"{prefix}coxa", f"{prefix}femur", f"{g.coxa_length!r} 0 0", "0 -1 0"),
            joint("knee", 2, f"{prefix}femur", f"{prefix}tibia", f"0 0 {-g.femur_length!r}", "0 1 0"),
            f'<joint name="{prefix}tcp_fixed" type="fixed"><parent link="{prefix}tibia"/>'
            f'<child link="{prefix}tcp"/><origin xyz="0 0 {-g.tibia_length!r}"/></joint>',
        ]
    )


def leg_urdf(spec: LegSpec) -> str:
    mount = (
        '<link name="mount"><inertial><origin xyz="0 0 0"/><mass value="1"/>'
        '<inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"/></inertial></link>'
    )
    legs = leg_links("", "mount", "0 0 0", 0.0, LegGeometry.nominal(spec), spec)
    return f'<?xml version="1.0"?><robot name="leg">{mount}{legs}</robot>'
