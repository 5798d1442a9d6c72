"""Composition of one MuJoCo model: world, N arms, a task's fixtures, cameras, physics options."""

from __future__ import annotations

from dataclasses import dataclass, field

from sim import panda


@dataclass(frozen=True)
class ArmMount:
    """Where one arm's base sits in the world (the wrench and TCP pose are
    reported in this frame)."""

    prefix: str = "a0_"
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float = 0.0
    # Collision bits of the arm's geoms (and of the tools a task gives it: `tool_bits`).
    contype: int = panda.ARM_CONTYPE
    conaffinity: int = panda.ARM_CONAFFINITY

    @property
    def tool_bits(self) -> str:
        """The MJCF collision attributes a tool held by this arm uses (it then never collides
        with its own arm)."""
        return f'contype="{self.contype}" conaffinity="{self.conaffinity}"'


@dataclass(frozen=True)
class TaskFragment:
    """The MJCF a task contributes: fixtures in the world, tools held by each arm, extras."""

    worldbody: str = ""
    tools: dict[str, str] = field(default_factory=dict)  # arm prefix -> MJCF inside that hand
    assets: str = ""
    equality: str = ""
    tendon: str = ""
    external_camera: str = (
        '<camera name="external" pos="1.25 0.0 0.55" xyaxes="0 1 0 -0.4 0 0.92" fovy="50"/>'
    )


PHYSICS_OPTIONS = (
    '<option timestep="0.001" integrator="implicitfast" cone="elliptic" impratio="10" '
    'jacobian="dense"><flag multiccd="enable"/></option>'
)
# Shadows and multisampling off: offscreen frames then cost well under a millisecond on a CPU.
VISUAL = (
    '<visual><quality shadowsize="0" offsamples="0"/><global offwidth="640" offheight="480"/>'
    '<headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/></visual>'
)


def build_mjcf(arms: tuple[ArmMount, ...], task: TaskFragment, name: str = "fdl") -> str:
    """The complete MJCF text of a scene: table at z = 0 in the world frame, arms mounted on it."""
    arm_bodies, actuators = [], []
    for arm in arms:
        arm_bodies.append(
            f'<body name="{arm.prefix}base" pos="{panda._fmt(arm.pos)}" euler="0 0 {arm.yaw}">'
            f'<geom type="cylinder" size="0.06 0.03" pos="0 0 0.03" rgba="0.9 0.9 0.92 1" '
            f'contype="0" conaffinity="0"/>'
            f"{panda.arm_mjcf(arm.prefix, task.tools.get(arm.prefix, ''), arm.contype, arm.conaffinity)}</body>"  # noqa: E501
        )
        actuators.append(panda.arm_actuators_mjcf(arm.prefix))
    world = (
        '<geom name="table" type="box" pos="0.5 0 -0.02" size="0.6 0.8 0.02" rgba="0.55 0.45 '
        f'0.35 1" contype="{panda.WORLD_CONTYPE}" conaffinity="{panda.WORLD_CONAFFINITY}" '
        'friction="0.6 0.005 0.0001"/><light pos="0.5 0 1.5" dir="0 0 -1" castshadow="false" '
        'diffuse="0.6 0.6 0.6"/>'
    )
    return (
        f'<mujoco model="{name}"><compiler angle="radian" eulerseq="XYZ" autolimits="true"/>'
        f"{PHYSICS_OPTIONS}{VISUAL}"
        f'<default><geom solref="0.004 1" solimp="0.95 0.99 0.001"/></default>'
        f"<asset>{task.assets}</asset>"
        f"<worldbody>{world}{task.external_camera}{''.join(arm_bodies)}{task.worldbody}</worldbody>"
        f"<tendon>{task.tendon}</tendon><equality>{task.equality}</equality>"
        f"<actuator>{''.join(actuators)}</actuator></mujoco>"
    )
