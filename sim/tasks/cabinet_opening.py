"""Cabinet opening: pull a cabinet door open by its vertical bar handle, the
fingertips hooked behind it.

The door faces the robot (-x) and swings toward it on a vertical hinge on its +y side. The hinge
sits on a cranked arm hidden behind the cabinet side, so the handle-to-hinge distance (the radius
of the handle's arc) varies by +-3 cm per episode and only contact reveals it, together with the
hinge's friction and damping. The gripper cages the bar between its open fingers, the rear
finger in the gap between bar and door, and pulls on it; the polished bar slides along the flat
fingertip, so a hand that leaves the true arc by about a finger's half width slips off. No weld:
the door moves only by finger contact. Success: the door opened to SUCCESS_ANGLE with the peak
contact force below DAMAGE_N (a handle screwed into chipboard tears out at about that force).
"""

from __future__ import annotations

import mujoco
import numpy as np

from sim import panda
from sim.geometry import DOWN, rot_z
from sim.scene import TaskFragment
from sim.tasks import register
from sim.tasks.base import EpisodeParams, StartPose, Task

DOOR_TOP = 0.30  # z of the door's top edge, m
DOOR_BOTTOM = 0.02
DOOR_THICKNESS = 0.018
RADIUS = 0.24  # nominal distance along the door from the hinge axis to the handle bar, m
RADIUS_RANGE = 0.03  # hidden hinge position bound (+-), m
FREE_EDGE = 0.04  # door beyond the handle on the free side, m
STANDOFF = 0.045  # handle bar axis in front of the door face, m
BAR_RADIUS = 0.007
BAR_LOW = DOOR_TOP - 0.09  # the bar spans BAR_LOW..DOOR_TOP; two standoffs carry its lower part
FRICTIONLOSS = (0.3, 1.5)  # hidden hinge dry friction range, N*m
DAMPING = (0.2, 1.5)  # hidden hinge viscous damping range, N*m*s/rad
SUCCESS_ANGLE = np.deg2rad(60.0)
DAMAGE_N = 40.0
# The hand cages the bar pointing down, yawed so its fingers close along the door normal, opened to
# leave about 8 mm between each finger and the bar.
GRASP_ROT = rot_z(np.pi / 2) @ DOWN
GRASP_OPENING = 0.3
PALM = panda.TCP_OFFSET - 0.06  # the palm (the hand box's face toward the fingers) above the TCP, m


@register
class CabinetOpening(Task):
    name = "cabinet_opening"
    damage_limit_n = DAMAGE_N
    instruction = "open the cabinet door"
    time_limit = 15.0

    def fragment(self) -> TaskFragment:
        world = f'contype="{panda.WORLD_CONTYPE}" conaffinity="{panda.WORLD_CONAFFINITY}"'
        # The door collides with the arm only: it never touches the carcass it swings away from.
        door = f'contype="0" conaffinity="{panda.ARM_CONTYPE}"'
        # priority: the handle's low friction (polished metal) wins over the rubber fingertips.
        metal = f'{door} priority="1" friction="0.2 0.005 0.0001" rgba="0.75 0.75 0.78 1"'
        t, half_z = DOOR_THICKNESS, (DOOR_TOP - DOOR_BOTTOM) / 2
        panel_half_y = (RADIUS - RADIUS_RANGE + FREE_EDGE) / 2  # hinge edge at the shortest radius
        standoffs = "".join(
            f'<geom type="box" pos="{-STANDOFF / 2} {-RADIUS} {z}" size="{STANDOFF / 2} 0.005 '
            f'0.005" {metal}/>'
            for z in (BAR_LOW + 0.01, BAR_LOW + 0.035)
        )
        # Door frame: on its front face at the nominal hinge's y; the hinge axis (at the back face)
        # moves within it per episode.
        door_body = (
            f'<body name="door" pos="0 {RADIUS} 0"><joint name="hinge" type="hinge" pos="{t} 0 0" '
            'axis="0 0 -1" range="0 1.9" damping="0.5" frictionloss="0.5"/><geom name="door" '
            f'type="box" pos="{t / 2} {-RADIUS_RANGE - panel_half_y} {DOOR_BOTTOM + half_z}" '
            f'size="{t / 2} {panel_half_y} {half_z}" density="600" rgba="0.85 0.8 0.7 1" '
            f'{door}/><geom name="handle" type="capsule" fromto="{-STANDOFF} {-RADIUS} {BAR_LOW} '
            f'{-STANDOFF} {-RADIUS} {DOOR_TOP}" size="{BAR_RADIUS}" {metal}/>{standoffs}</body>'
        )
        carcass_half = (0.15, (RADIUS + RADIUS_RANGE + FREE_EDGE) / 2, DOOR_TOP / 2)
        carcass_pos = (
            t + 0.002 + carcass_half[0],
            (RADIUS + RADIUS_RANGE - FREE_EDGE) / 2,
            carcass_half[2],
        )
        # Cabinet frame: origin on the door's front face at the handle's y (placed per episode).
        cabinet = (
            '<body name="cabinet" pos="0.6 0 0"><geom name="carcass" type="box" '
            f'pos="{panda._fmt(carcass_pos)}" size="{panda._fmt(carcass_half)}" rgba="0.6 0.55 '
            f'0.5 1" {world}/>{door_body}</body>'
        )
        return TaskFragment(worldbody=cabinet)

    def bind(self, model: mujoco.MjModel) -> None:
        self._cabinet = model.body("cabinet").id
        self._hinge = model.joint("hinge").id
        self._qadr = model.jnt_qposadr[self._hinge]
        self._dof = model.jnt_dofadr[self._hinge]

    def sample(self, rng: np.random.Generator) -> EpisodeParams:
        return EpisodeParams(
            visible={
                "door_x": float(rng.uniform(0.60, 0.64)),
                "handle_y": float(rng.uniform(-0.08, -0.02)),
                "start_dx": float(rng.uniform(-0.04, 0.04)),
                "start_dy": float(rng.uniform(-0.04, 0.04)),
            },
            hidden={
                "radius": float(RADIUS + rng.uniform(-RADIUS_RANGE, RADIUS_RANGE)),
                "frictionloss": float(rng.uniform(*FRICTIONLOSS)),
                "damping": float(rng.uniform(*DAMPING)),
            },
        )

    def apply(self, model, data, params) -> None:
        v, h = params.visible, params.hidden
        model.body_pos[self._cabinet] = (v["door_x"], v["handle_y"], 0.0)
        model.jnt_pos[self._hinge] = (DOOR_THICKNESS, h["radius"] - RADIUS, 0.0)
        model.dof_frictionloss[self._dof] = h["frictionloss"]
        model.dof_damping[self._dof] = h["damping"]

    def start_pose(self, params) -> StartPose:
        v = params.visible
        pos = np.array(
            [self.handle_x(v) + v["start_dx"], v["handle_y"] + v["start_dy"], DOOR_TOP + 0.08]
        )
        return StartPose(pos[None], GRASP_ROT[None], np.array([GRASP_OPENING]))

    def lowest_contact(self) -> float:
        """The palm on the top of the door and the bar (the fingers then cage the bar)."""
        return DOOR_TOP - PALM

    @staticmethod
    def handle_x(visible: dict[str, float]) -> float:
        return visible["door_x"] - STANDOFF

    def objects(self, model, data) -> dict[str, np.ndarray]:
        """The closed door as seen at the start: its front face centre and the handle bar's top."""
        v = self.params.visible
        door_y = v["handle_y"] + (RADIUS - RADIUS_RANGE - FREE_EDGE) / 2
        return {
            "cabinet": np.array(
                [v["door_x"], door_y, (DOOR_TOP + DOOR_BOTTOM) / 2, 1.0, 0.0, 0.0, 0.0]
            ),
            "handle": np.array([self.handle_x(v), v["handle_y"], DOOR_TOP, 1.0, 0.0, 0.0, 0.0]),
        }

    def door_angle(self, data: mujoco.MjData) -> float:
        """Opening angle of the door, rad (0 = closed)."""
        return float(data.qpos[self._qadr])

    def success(self, model, data) -> bool:
        return bool(self.door_angle(data) >= SUCCESS_ANGLE and not self.damaged())
