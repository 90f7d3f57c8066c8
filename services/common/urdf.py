"""The rig's URDF, generated from the one :class:`~services.common.leg_model.LegParams`.

The simulator must not have its own idea of the leg, so its URDF is written
from the same numbers the EKF and the planner use, with the same conventions
as :mod:`services.common.leg_model`:

* base link ``thigh``: origin at the hip joint, femur along −z at θh = 0;
* ``knee`` joint (revolute, axis +y): positive = flexion = ``R_y(+θk)``;
  the ``shank`` link frame is the knee point;
* ``ankle`` joint (revolute, axis −y): positive = dorsiflexion = ``R_y(−θa)``;
  the ``foot`` link frame is the ankle point;
* fixed links ``imu`` and ``lidar`` (thigh) at their mountings, ``heel`` and
  ``toe`` (foot) at the LegModel heel and toe points, and ``knee_point`` /
  ``ankle_point`` marking the joints.  Point links carry their (tiny) inertia
  at their own origin: pybullet keeps a link's local inertial frame in single
  precision but its world centre of mass in double, so these links' world
  positions are exact to ~1e-15 m.  The LIDAR beam is the
  ``lidar`` link's −z axis.

The base's inertial origin is the hip itself: pybullet places a base by its
inertial frame, and the rig drives the thigh kinematically (its mass never
matters), so this keeps ``resetBasePositionAndOrientation`` in hip coordinates.

The foot's collision geometry is a thin capsule whose lowest line runs from the
heel point to the toe point, so on flat ground the heel and toe points are
where the foot touches.  (A box would do too, but Bullet rounds box corners by
its collision margin, which moves the contact off the heel/toe points.)

Tests: ``tests/common/test_urdf.py`` checks, in pybullet, that every link frame
agrees with :meth:`LegModel.forward` to 1e-9 m over random poses.
"""
from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass

import numpy as np

from services.common.leg_model import LegParams

# Child links besides the base "thigh"; pybullet numbers them in its own
# (tree-traversal) order, so look indices up with :func:`link_indices`.
LINKS = ("shank", "foot", "imu", "lidar", "heel", "toe", "knee_point", "ankle_point")

# Radius of the sole capsule: small, so the contact stays within a few mm of
# the heel/toe points when the foot is pitched.
SOLE_RADIUS_M = 0.004


@dataclass(frozen=True)
class LegMasses:
    """Inertial parameters of the prosthesis (kg, m).

    Plausible for a powered knee-and-ankle prosthesis like the CMU leg or the
    Open Source Leg: the knee actuator sits in the thigh part (driven
    kinematically, so its mass does not matter), the ankle actuator in the shank.
    """

    thigh_kg: float = 3.0
    shank_kg: float = 2.2
    shank_com_m: float = 0.18       # below the knee
    foot_kg: float = 0.7
    foot_com_m: tuple[float, float] = (0.04, -0.05)  # (forward, up) of the ankle


def _fmt(v) -> str:
    return " ".join(repr(float(x)) for x in v)


def _inertial(mass: float, com, ixx: float, iyy: float, izz: float) -> str:
    return (f'<inertial><origin xyz="{_fmt(com)}" rpy="0 0 0"/><mass value="{mass!r}"/>'
            f'<inertia ixx="{ixx!r}" ixy="0" ixz="0" iyy="{iyy!r}" iyz="0" izz="{izz!r}"/></inertial>')


def _rod_inertia(m: float, length: float) -> float:
    return m * length * length / 12.0 + 1e-5


def leg_urdf(params: LegParams | None = None, masses: LegMasses | None = None,
             knee_range_rad: tuple[float, float] = (math.radians(-2.0), math.radians(125.0)),
             ankle_range_rad: tuple[float, float] = (math.radians(-32.0), math.radians(27.0)),
             knee_effort_nm: float = 150.0, ankle_effort_nm: float = 150.0,
             knee_vel_rad_s: float = 12.0, ankle_vel_rad_s: float = 8.0) -> str:
    """The URDF text of the prosthetic leg for ``params``.

    The joint ranges here are the hard stops of the hardware, slightly outside
    the command limits, so the command limiter, not the stop, is what normally
    bounds the motion.
    """
    p = params or LegParams()
    m = masses or LegMasses()
    lt, ls, ah, hb, tf = p.thigh_length_m, p.shank_length_m, p.ankle_height_m, p.heel_back_m, p.toe_forward_m
    tiny = _inertial(1e-3, (0, 0, 0), 1e-7, 1e-7, 1e-7)
    sole_len = hb + tf
    sole_mid_x = (tf - hb) / 2.0
    foot_i = _rod_inertia(m.foot_kg, sole_len)
    # Capsules in URDF lie along the link's z; rotate by +90° about y to lie along x.
    sole = (f'<collision><origin xyz="{_fmt((sole_mid_x, 0.0, -ah + SOLE_RADIUS_M))}" '
            f'rpy="0 {math.pi / 2!r} 0"/>'
            f'<geometry><capsule radius="{SOLE_RADIUS_M!r}" length="{sole_len!r}"/></geometry></collision>')
    return f"""<?xml version="1.0"?>
<robot name="swingsafe_leg">
  <link name="thigh">{_inertial(m.thigh_kg, (0, 0, 0), _rod_inertia(m.thigh_kg, lt), _rod_inertia(m.thigh_kg, lt), 1e-3)}</link>
  <link name="shank">{_inertial(m.shank_kg, (0, 0, -m.shank_com_m), _rod_inertia(m.shank_kg, ls), _rod_inertia(m.shank_kg, ls), 2e-3)}</link>
  <link name="foot">{_inertial(m.foot_kg, (m.foot_com_m[0], 0, m.foot_com_m[1]), 1e-3, foot_i, foot_i)}{sole}</link>
  <link name="imu">{tiny}</link>
  <link name="lidar">{tiny}</link>
  <link name="heel">{tiny}</link>
  <link name="toe">{tiny}</link>
  <link name="knee_point">{tiny}</link>
  <link name="ankle_point">{tiny}</link>
  <joint name="knee" type="revolute">
    <parent link="thigh"/><child link="shank"/>
    <origin xyz="0 0 {-lt!r}" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="{knee_range_rad[0]!r}" upper="{knee_range_rad[1]!r}" effort="{knee_effort_nm!r}" velocity="{knee_vel_rad_s!r}"/>
  </joint>
  <joint name="ankle" type="revolute">
    <parent link="shank"/><child link="foot"/>
    <origin xyz="0 0 {-ls!r}" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="{ankle_range_rad[0]!r}" upper="{ankle_range_rad[1]!r}" effort="{ankle_effort_nm!r}" velocity="{ankle_vel_rad_s!r}"/>
  </joint>
  <joint name="imu_mount" type="fixed">
    <parent link="thigh"/><child link="imu"/>
    <origin xyz="{_fmt(p.imu_offset_m)}" rpy="{_fmt(np.radians(p.imu_rpy_deg))}"/>
  </joint>
  <joint name="lidar_mount" type="fixed">
    <parent link="thigh"/><child link="lidar"/>
    <origin xyz="{_fmt(p.lidar_offset_m)}" rpy="{_fmt(np.radians(p.lidar_rpy_deg))}"/>
  </joint>
  <joint name="heel_point" type="fixed">
    <parent link="foot"/><child link="heel"/>
    <origin xyz="{_fmt((-hb, 0.0, -ah))}" rpy="0 0 0"/>
  </joint>
  <joint name="toe_point" type="fixed">
    <parent link="foot"/><child link="toe"/>
    <origin xyz="{_fmt((tf, 0.0, -ah))}" rpy="0 0 0"/>
  </joint>
  <joint name="knee_mark" type="fixed">
    <parent link="shank"/><child link="knee_point"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="ankle_mark" type="fixed">
    <parent link="foot"/><child link="ankle_point"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
</robot>
"""


def link_indices(body: int, client: int = 0) -> dict[str, int]:
    """Link name → pybullet link index (also the index of the joint that carries it)."""
    import pybullet as pb

    out = {}
    for i in range(pb.getNumJoints(body, physicsClientId=client)):
        info = pb.getJointInfo(body, i, physicsClientId=client)
        out[info[12].decode()] = i
    missing = set(LINKS) - set(out)
    if missing:
        raise ValueError(f"URDF body {body} lacks links {sorted(missing)}")
    return out


def urdf_transforms(text: str) -> dict[str, tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """Per joint (parent, origin xyz, origin rotation, axis), parsed back in double precision.

    pybullet stores link frames in single precision, so this is how a test can
    check the URDF text itself against LegModel to 1e-9 m.
    """
    import xml.etree.ElementTree as ET

    from services.common.leg_model import rpy_matrix

    out = {}
    for j in ET.fromstring(text).findall("joint"):
        o = j.find("origin")
        xyz = np.array([float(v) for v in o.get("xyz").split()])
        rpy = np.array([float(v) for v in o.get("rpy").split()])
        ax = j.find("axis")
        axis = np.array([float(v) for v in ax.get("xyz").split()]) if ax is not None else np.zeros(3)
        out[j.find("child").get("link")] = (j.find("parent").get("link"), xyz,
                                           rpy_matrix(np.degrees(rpy)), axis)
    return out


def write_leg_urdf(params: LegParams | None = None, directory: str | None = None, **kw) -> str:
    """Write the URDF to a file (pybullet loads from paths) and return the path."""
    text = leg_urdf(params, **kw)
    fd, path = tempfile.mkstemp(prefix="swingsafe_leg_", suffix=".urdf", dir=directory)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return path
