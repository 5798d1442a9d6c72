"""Franka Emika Panda: one table of kinematic and inertial numbers, rendered as MJCF and URDF.

Both descriptions come from the same numbers (the public Panda figures also used by MuJoCo
Menagerie), so MuJoCo's simulation and pytorch-kinematics' batched FK/Jacobians agree exactly.
Geometry is ours: primitive capsules and boxes, no meshes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HALF_PI = np.pi / 2


@dataclass(frozen=True)
class Link:
    """One arm link: the joint that moves it and its body frame relative to the parent."""

    name: str
    pos: tuple[float, float, float]
    rpy: tuple[float, float, float]  # fixed-axis roll-pitch-yaw of the body frame in the parent
    joint_range: tuple[float, float]
    torque_limit: float
    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float]  # principal moments about the COM, body axes
    capsule: tuple[
        tuple[float, float, float], tuple[float, float, float], float
    ]  # from, to, radius


LINKS: tuple[Link, ...] = (
    Link(
        "link1",
        (0, 0, 0.333),
        (0, 0, 0),
        (-2.8973, 2.8973),
        87.0,
        4.970684,
        (0.003875, 0.002081, -0.04762),
        (0.70337, 0.70661, 0.009117),
        ((0, 0, -0.19), (0, 0, -0.03), 0.06),
    ),
    Link(
        "link2",
        (0, 0, 0),
        (-HALF_PI, 0, 0),
        (-1.7628, 1.7628),
        87.0,
        0.646926,
        (-0.003141, -0.02872, 0.003495),
        (0.007962, 0.02811, 0.025995),
        ((0, 0, 0), (0, -0.19, 0), 0.06),
    ),
    Link(
        "link3",
        (0, -0.316, 0),
        (HALF_PI, 0, 0),
        (-2.8973, 2.8973),
        87.0,
        3.228604,
        (0.027518, 0.039252, -0.066502),
        (0.037242, 0.036155, 0.01083),
        ((0.0825, 0, -0.1), (0.0825, 0, 0), 0.055),
    ),
    Link(
        "link4",
        (0.0825, 0, 0),
        (HALF_PI, 0, 0),
        (-3.0718, -0.0698),
        87.0,
        3.587895,
        (-0.05317, 0.104419, 0.027454),
        (0.025853, 0.019552, 0.028323),
        ((-0.0825, 0.0, 0), (-0.0825, 0.2, 0), 0.055),
    ),
    Link(
        "link5",
        (-0.0825, 0.384, 0),
        (-HALF_PI, 0, 0),
        (-2.8973, 2.8973),
        12.0,
        1.225946,
        (-0.011953, 0.041065, -0.038437),
        (0.035549, 0.029474, 0.008627),
        ((0, 0.08, -0.22), (0, 0.08, -0.12), 0.045),
    ),
    Link(
        "link6",
        (0, 0, 0),
        (HALF_PI, 0, 0),
        (-0.0175, 3.7525),
        12.0,
        1.666555,
        (0.060149, -0.014117, -0.010517),
        (0.001964, 0.004354, 0.005433),
        ((0.088, 0, -0.02), (0.088, 0, 0.02), 0.045),
    ),
    Link(
        "link7",
        (0.088, 0, 0),
        (HALF_PI, 0, 0),
        (-2.8973, 2.8973),
        12.0,
        0.735522,
        (0.010517, -0.004252, 0.061597),
        (0.012516, 0.010027, 0.004815),
        ((0, 0, 0.03), (0, 0, 0.08), 0.04),
    ),
)
HAND_POS = (0.0, 0.0, 0.107)  # flange offset along link7 z
HAND_RPY = (0.0, 0.0, -np.pi / 4)  # the hand is mounted at -45 deg about the flange z axis
HAND_MASS, HAND_COM, HAND_INERTIA = 0.73, (-0.01, 0.0, 0.03), (0.001, 0.0025, 0.0017)
TCP_OFFSET = 0.1034  # fingertip centre along the hand z axis
FINGER_BASE = 0.0584  # finger joint origin along the hand z axis
FINGER_TRAVEL = 0.04  # per finger, m (gripper fully open = 8 cm)
FINGER_FORCE = 40.0  # per finger, N
READY_Q = (0.0, -0.6, 0.0, -2.4, 0.0, 1.8, np.pi / 4)
N_JOINTS = len(LINKS)

# Collision bits: arm geoms collide with the world but never with each other.
ARM_CONTYPE, ARM_CONAFFINITY = 2, 1
WORLD_CONTYPE, WORLD_CONAFFINITY = 1, 3
# A second arm in the same scene: its geoms collide with the world (bit 1) and with the first arm
# (bit 2), never with each other (4 & 3 == 0), so two arms that touch produce
# contacts a task can detect.
SECOND_ARM_CONTYPE, SECOND_ARM_CONAFFINITY = 4, 3


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def _euler_attr(rpy) -> str:
    # MuJoCo's eulerseq "XYZ" (fixed axes, x then y then z) equals URDF rpy.
    return f'euler="{_fmt(rpy)}"'


def arm_mjcf(
    prefix: str, tool_xml: str = "", contype: int = ARM_CONTYPE, conaffinity: int = ARM_CONAFFINITY
) -> str:
    """MJCF bodies of one arm (link1 .. fingers) to be placed inside its base body.

    Names are prefixed with `prefix` (e.g. "a0_"), so several arms coexist in one model.
    `tool_xml` is inserted into the hand body: a rigidly held tool (plug, wiper, hook).
    `contype` / `conaffinity` are the collision bits of the arm's geoms (a second arm gets bits that
    collide with the first arm but not with itself, see sim/scene.py).
    """
    geom = f'contype="{contype}" conaffinity="{conaffinity}" group="1"'
    xml, closing = [], []
    for link in LINKS:
        (fx, fy, fz), (tx, ty, tz), radius = link.capsule
        xml.append(
            f'<body name="{prefix}{link.name}" pos="{_fmt(link.pos)}" '
            f'{_euler_attr(link.rpy)}><inertial pos="{_fmt(link.com)}" mass="{link.mass}" '
            f'diaginertia="{_fmt(link.inertia)}"/><joint name="{prefix}j{link.name[-1]}" axis="0 '
            f'0 1" range="{_fmt(link.joint_range)}" armature="0.1" damping="0.5"/><geom '
            f'type="capsule" fromto="{fx} {fy} {fz} {tx} {ty} {tz}" size="{radius}" rgba="0.92 '
            f'0.92 0.95 1" {geom}/>'
        )
        closing.append("</body>")
    finger = (
        'type="box" size="0.009 0.006 0.022" friction="1.2 0.02 0.001" condim="4" '
        f'rgba="0.2 0.2 0.2 1" contype="{contype}" conaffinity="{conaffinity}"'
    )
    xml.append(
        f'<body name="{prefix}hand" pos="{_fmt(HAND_POS)}" {_euler_attr(HAND_RPY)}>'
        f'<inertial pos="{_fmt(HAND_COM)}" mass="{HAND_MASS}" diaginertia="{_fmt(HAND_INERTIA)}"/>'
        f'<geom type="box" pos="0 0 0.03" size="0.03 0.095 0.03" rgba="0.92 0.92 0.95 1" {geom}/>'
        f'<site name="{prefix}tcp" pos="0 0 {TCP_OFFSET}" size="0.005" rgba="1 0 0 0.5"/>'
        f'<camera name="{prefix}wrist" pos="0.07 0 0.02" xyaxes="0 -1 0 -0.95 0 -0.3" fovy="70"/>'
        f"{tool_xml}"
        f'<body name="{prefix}left_finger" pos="0 0 {FINGER_BASE}">'
        f'<inertial pos="0 0 0.02" mass="0.015" diaginertia="2e-6 2e-6 1e-6"/>'
        f'<joint name="{prefix}finger_left" type="slide" axis="0 1 0" range="0 {FINGER_TRAVEL}" '
        'damping="5"/>'
        f'<geom pos="0 0.009 0.027" {finger}/></body>'
        f'<body name="{prefix}right_finger" pos="0 0 {FINGER_BASE}">'
        f'<inertial pos="0 0 0.02" mass="0.015" diaginertia="2e-6 2e-6 1e-6"/>'
        f'<joint name="{prefix}finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_TRAVEL}" '
        'damping="5"/>'
        f'<geom pos="0 -0.009 0.027" {finger}/></body>'
        "</body>"
    )
    xml.extend(closing)
    return "".join(xml)


def arm_actuators_mjcf(prefix: str) -> str:
    """Torque motors with the Panda's joint limits, and position-servoed fingers."""
    motors = "".join(
        f'<motor name="{prefix}m{i + 1}" joint="{prefix}j{i + 1}" ctrllimited="true" '
        f'ctrlrange="{-link.torque_limit} {link.torque_limit}"/>'
        for i, link in enumerate(LINKS)
    )
    fingers = "".join(
        f'<position name="{prefix}{side}_finger" joint="{prefix}finger_{side}" kp="800" kv="20" '
        f'ctrlrange="0 {FINGER_TRAVEL}" forcerange="{-FINGER_FORCE} {FINGER_FORCE}"/>'
        for side in ("left", "right")
    )
    return motors + fingers


def panda_urdf() -> str:
    """URDF of the arm chain base -> tcp with the same numbers as `arm_mjcf` (no fingers)."""

    def inertial(mass, com, inertia):
        ixx, iyy, izz = inertia
        return (
            f'<inertial><origin xyz="{_fmt(com)}" rpy="0 0 0"/><mass value="{mass}"/>'
            f'<inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/></inertial>'
        )

    parts = ['<?xml version="1.0"?><robot name="panda"><link name="base"/>']
    parent = "base"
    for i, link in enumerate(LINKS):
        lo, hi = link.joint_range
        parts.append(
            f'<link name="{link.name}">{inertial(link.mass, link.com, link.inertia)}</link><joint '
            f'name="j{i + 1}" type="revolute"><parent link="{parent}"/><child '
            f'link="{link.name}"/><origin xyz="{_fmt(link.pos)}" rpy="{_fmt(link.rpy)}"/><axis '
            f'xyz="0 0 1"/><limit lower="{lo}" upper="{hi}" effort="{link.torque_limit}" '
            'velocity="2.6"/></joint>'
        )
        parent = link.name
    parts.append(
        f'<link name="hand">{inertial(HAND_MASS, HAND_COM, HAND_INERTIA)}</link>'
        f'<joint name="hand_mount" type="fixed"><parent link="link7"/><child link="hand"/>'
        f'<origin xyz="{_fmt(HAND_POS)}" rpy="{_fmt(HAND_RPY)}"/></joint>'
        '<link name="tcp"/>'
        '<joint name="tcp_mount" type="fixed"><parent link="hand"/><child link="tcp"/>'
        f'<origin xyz="0 0 {TCP_OFFSET}" rpy="0 0 0"/></joint></robot>'
    )
    return "".join(parts)
