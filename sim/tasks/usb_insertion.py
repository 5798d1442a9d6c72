"""USB insertion: push a held USB-A plug into a socket whose true position differs from what the
cameras resolve by a few millimetres. Clearance is 0.4 mm per side, so an aligned plug slides in
while a misaligned one jams on the rim: only contact reveals the offset.

Variant `unseen`: a narrower, deeper port (USB-C-like plug, 8.4 x 2.6 mm) with the same clearance.

Damage: a plug forced in at DAMAGE_N or more is a lost episode. USB 2.0 rates a Standard-A connector
for at most 35 N of insertion force (USB Type-C for 5-20 N); pressing past that bends the
receptacle's contacts or its shell. 40 N is also twice the Cartesian collision threshold that
libfranka's example setup gives a Panda (20 N), so a real arm would have stopped too. The expert
peaks at 13.6 N on average (docs/simulator.md).
"""

from __future__ import annotations

import mujoco
import numpy as np

from sim import panda
from sim.geometry import DOWN
from sim.scene import TaskFragment
from sim.tasks import register
from sim.tasks.base import EpisodeParams, StartPose, Task

CLEARANCE = 0.0004  # per side, m
# Slightly compliant plastic-on-metal contact: the default (stiff) contact turns a 1 cm/s touch into
# single-tick impulses of 100+ N that no real plug insertion shows.
CONTACT = 'solref="0.01 1" solimp="0.95 0.99 0.001"'

WALL = 0.012
SOCKET_TOP = 0.03  # z of the socket rim above the table
PLUG_LENGTH = 0.03  # tip of the plug below the TCP
DAMAGE_N = 40.0  # true contact force that damages the port or the plug, N (module docstring)
GEOMETRY = {  # variant -> plug half extents (x, y), socket depth
    "default": (0.00225, 0.006, 0.015),
    "unseen": (0.0013, 0.0042, 0.018),
}


@register
class UsbInsertion(Task):
    name = "usb_insertion"
    instruction = "insert the usb plug into the port"
    time_limit = 14.0
    damage_limit_n = DAMAGE_N
    variants = ("default", "unseen")
    max_offset = 0.0025  # hidden socket offset bound per axis, m
    success_depth = 0.010  # plug tip this far below the rim counts as inserted

    def fragment(self) -> TaskFragment:
        hx, hy, depth = GEOMETRY[self.variant]
        ox, oy = hx + CLEARANCE, hy + CLEARANCE  # opening half extents
        world = (
            f'contype="{panda.WORLD_CONTYPE}" conaffinity="{panda.WORLD_CONAFFINITY}" '
            f'friction="0.3 0.005 0.0001" {CONTACT}'
        )
        floor_z = SOCKET_TOP - depth
        walls = [  # (pos, half size) of four walls around the opening and the floor block
            ((ox + WALL / 2, 0, SOCKET_TOP / 2), (WALL / 2, oy + WALL, SOCKET_TOP / 2)),
            ((-ox - WALL / 2, 0, SOCKET_TOP / 2), (WALL / 2, oy + WALL, SOCKET_TOP / 2)),
            ((0, oy + WALL / 2, SOCKET_TOP / 2), (ox, WALL / 2, SOCKET_TOP / 2)),
            ((0, -oy - WALL / 2, SOCKET_TOP / 2), (ox, WALL / 2, SOCKET_TOP / 2)),
            ((0, 0, floor_z / 2), (ox, oy, floor_z / 2)),
        ]
        geoms = "".join(
            f'<geom type="box" pos="{panda._fmt(p)}" size="{panda._fmt(s)}" rgba="0.15 0.15 0.18 '
            f'1" {world}/>'
            for p, s in walls
        )
        plug = (
            f'contype="{panda.ARM_CONTYPE}" conaffinity="{panda.ARM_CONAFFINITY}" friction="0.3 '
            f'0.005 0.0001" {CONTACT}'
        )
        tip = panda.TCP_OFFSET + PLUG_LENGTH
        # Plug long side along the hand's y axis (world y when the hand points down).
        tool = (
            f'<geom name="plug_housing" type="box" pos="0 0 {panda.TCP_OFFSET - 0.004}" '
            f'size="0.005 0.009 0.012" rgba="0.1 0.3 0.8 1" {plug}/><geom name="plug" type="box" '
            f'pos="0 0 {tip - 0.011}" size="{hx} {hy} 0.011" rgba="0.75 0.75 0.78 1" {plug}/>'
        )
        return TaskFragment(
            worldbody=f'<body name="socket" pos="0.5 0 0">{geoms}</body>', tools={"a0_": tool}
        )

    def bind(self, model: mujoco.MjModel) -> None:
        self._socket = model.body("socket").id
        self._site = model.site("a0_tcp").id

    def sample(self, rng: np.random.Generator) -> EpisodeParams:
        return EpisodeParams(
            visible={
                "socket_x": float(rng.uniform(0.45, 0.58)),
                "socket_y": float(rng.uniform(-0.12, 0.12)),
                "start_dx": float(rng.uniform(-0.05, 0.05)),
                "start_dy": float(rng.uniform(-0.05, 0.05)),
            },
            hidden={
                "offset_x": float(rng.uniform(-self.max_offset, self.max_offset)),
                "offset_y": float(rng.uniform(-self.max_offset, self.max_offset)),
            },
        )

    def apply(self, model, data, params) -> None:
        v, h = params.visible, params.hidden
        model.body_pos[self._socket] = (
            v["socket_x"] + h["offset_x"],
            v["socket_y"] + h["offset_y"],
            0.0,
        )

    def start_pose(self, params) -> StartPose:
        v = params.visible
        pos = np.array([v["socket_x"] + v["start_dx"], v["socket_y"] + v["start_dy"], 0.18])
        return StartPose(pos[None], DOWN[None], np.zeros(1))

    def objects(self, model, data) -> dict[str, np.ndarray]:
        v = self.params.visible
        return {"socket": np.array([v["socket_x"], v["socket_y"], SOCKET_TOP, 1.0, 0.0, 0.0, 0.0])}

    def lowest_contact(self) -> float:
        """The plug tip on the socket floor."""
        return SOCKET_TOP - GEOMETRY[self.variant][2] + PLUG_LENGTH

    def plug_tip(self, data) -> np.ndarray:
        return (
            data.site_xpos[self._site]
            + data.site_xmat[self._site].reshape(3, 3)[:, 2] * PLUG_LENGTH
        )

    def success(self, model, data) -> bool:
        tip = self.plug_tip(data)
        socket = data.xpos[self._socket]
        hx, hy, _ = GEOMETRY[self.variant]
        inside = (
            abs(tip[0] - socket[0]) < hx + CLEARANCE and abs(tip[1] - socket[1]) < hy + CLEARANCE
        )
        return bool(inside and tip[2] < SOCKET_TOP - self.success_depth and not self.damaged())
