"""Plug insertion (bimanual): arm a0_ holds a socket bar steady in the air, arm a1_ inserts
a plug into its port.

The socket is a bar gripped at one end by a0_'s hand (its port REACH along the bar, opening up);
nothing but a0_'s impedance keeps it in place, so every push of the plug moves it unless the holder
pushes back. a1_ holds a plug like usb_insertion's and inserts it from above. Hidden, only contact
reveals it: where the bar sits in a0_'s grip, up to MAX_OFFSET per horizontal axis, so the port lies
that far from where the cameras (which see the holder's hand and the bar coarsely) put it,
with CLEARANCE per side.
Success: the plug tip SUCCESS_DEPTH inside the port (in the socket's frame), undamaged.

Damage: DAMAGE_N of true contact force on either hand (USB 2.0 rates a Standard-A connector for at
most 35 N of insertion force; usb_insertion's limit, for the same parts). Time limit 14 s.
"""

from __future__ import annotations

import mujoco
import numpy as np

from sim import panda
from sim.geometry import DOWN, rot_z
from sim.scene import TaskFragment
from sim.tasks import register
from sim.tasks.base import EpisodeParams, StartPose
from sim.tasks.bimanual.base import ARMS, BimanualTask

CLEARANCE = 0.0004  # per side, m
# slightly compliant plastic contact (usb_insertion)
CONTACT = 'solref="0.01 1" solimp="0.95 0.99 0.001"'
WALL = 0.012
DEPTH = 0.015  # port depth, m
BAR_THICKNESS = 0.03
BAR_TOP = 0.005  # the bar's top face above the holder's TCP, m
# port centre from the holder's TCP along the bar (world +y), m: keeps the wrists 3 cm apart
REACH = 0.16
PLUG_HALF = (0.00225, 0.006)  # plug half extents along hand x (world y) and hand y (world x)
PLUG_LENGTH = 0.03  # plug tip below the inserter's TCP
MAX_OFFSET = 0.0025  # hidden grip offset bound per axis, m
SUCCESS_DEPTH = 0.010
DAMAGE_N = 40.0
# Both hands point down with the fingers closing along world x (hand y): thin
# along the y between them.
HAND_ROT = rot_z(np.pi / 2) @ DOWN
# the fingers around the bar's 12 mm wide grip end (cosmetic: the bar is welded in the hand)
HOLDER_OPENING = 0.2


@register
class PlugInsertion(BimanualTask):
    name = "plug_insertion"
    instruction = "hold the socket steady and insert the plug"
    time_limit = 14.0
    damage_limit_n = DAMAGE_N
    working_tools = (
        "plug",
        "plug_housing",
        "socket_wall0",
        "socket_wall1",
        "socket_wall2",
        "socket_wall3",
        "socket_floor",
        "socket_bar",
    )

    def fragment(self) -> TaskFragment:
        holder, inserter = ARMS
        hx, hy = PLUG_HALF
        ox, oy = hx + CLEARANCE, hy + CLEARANCE
        bits = f'{holder.tool_bits} friction="0.3 0.005 0.0001" {CONTACT} rgba="0.15 0.15 0.18 1"'
        t = BAR_THICKNESS
        # Socket frame: hand axes (x = world y along the bar, z down), origin at the
        # port opening's centre.
        walls = [
            ((ox + WALL / 2, 0, t / 2), (WALL / 2, oy + WALL, t / 2)),
            ((-ox - WALL / 2, 0, t / 2), (WALL / 2, oy + WALL, t / 2)),
            ((0, oy + WALL / 2, t / 2), (ox, WALL / 2, t / 2)),
            ((0, -oy - WALL / 2, t / 2), (ox, WALL / 2, t / 2)),
        ]
        geoms = "".join(
            f'<geom name="socket_wall{i}" type="box" pos="{panda._fmt(p)}" '
            f'size="{panda._fmt(s)}" {bits}/>'
            for i, (p, s) in enumerate(walls)
        )
        geoms += (
            f'<geom name="socket_floor" type="box" pos="0 0 {(DEPTH + t) / 2}" size="{ox} {oy} '
            f'{(t - DEPTH) / 2}" '
            f"{bits}/>"
        )
        bar_start, bar_end = -REACH - 0.012, -ox - WALL
        geoms += (
            f'<geom name="socket_bar" type="box" pos="{(bar_start + bar_end) / 2} 0 {t / 2}" '
            f'size="{(bar_end - bar_start) / 2} 0.006 {t / 2}" {bits}/>'
        )
        socket = (
            f'<body name="socket" pos="{REACH} 0 {panda.TCP_OFFSET - BAR_TOP}">'
            f'<inertial pos="0 0 {t / 2}" mass="0.15" diaginertia="3e-4 3e-4 3e-5"/>{geoms}</body>'
        )
        plug_bits = f'{inserter.tool_bits} friction="0.3 0.005 0.0001" {CONTACT}'
        tip = panda.TCP_OFFSET + PLUG_LENGTH
        plug = (
            f'<geom name="plug_housing" type="box" pos="0 0 {panda.TCP_OFFSET - 0.004}" '
            'size="0.005 0.009 0.012" '
            f'rgba="0.1 0.3 0.8 1" {plug_bits}/>'
            f'<geom name="plug" type="box" pos="0 0 {tip - 0.011}" size="{hx} {hy} 0.011" '
            'rgba="0.75 0.75 0.78 1" '
            f"{plug_bits}/>"
        )
        return TaskFragment(tools={holder.prefix: socket, inserter.prefix: plug})

    def bind(self, model: mujoco.MjModel) -> None:
        super().bind(model)
        self._socket = model.body("socket").id
        self._holder_site = model.site("a0_tcp").id
        self._site = model.site("a1_tcp").id

    def sample(self, rng: np.random.Generator) -> EpisodeParams:
        return EpisodeParams(
            visible={
                "hold_x": float(rng.uniform(0.46, 0.56)),
                "hold_y": float(rng.uniform(-0.11, -0.07)),
                "hold_z": float(rng.uniform(0.13, 0.18)),
                "start_dx": float(rng.uniform(-0.04, 0.04)),
                "start_dy": float(rng.uniform(-0.01, 0.04)),
            },
            hidden={
                "offset_x": float(rng.uniform(-MAX_OFFSET, MAX_OFFSET)),
                "offset_y": float(rng.uniform(-MAX_OFFSET, MAX_OFFSET)),
            },
        )

    def apply(self, model, data, params) -> None:
        h = params.hidden  # hand x = world y, hand y = world x
        model.body_pos[self._socket] = (
            REACH + h["offset_y"],
            h["offset_x"],
            panda.TCP_OFFSET - BAR_TOP,
        )

    def start_pose(self, params) -> StartPose:
        v = params.visible
        holder = np.array([v["hold_x"], v["hold_y"], v["hold_z"]])
        port = holder + np.array([0.0, REACH, BAR_TOP])
        inserter = port + np.array([v["start_dx"], v["start_dy"], PLUG_LENGTH + 0.09])
        pos = np.stack([self.to_base(ARMS[0], holder), self.to_base(ARMS[1], inserter)])
        return StartPose(pos, np.stack([HAND_ROT, HAND_ROT]), np.array([HOLDER_OPENING, 0.0]))

    def objects(self, model, data) -> dict[str, np.ndarray]:
        """The port where the cameras put it: the holder's hand pose with the bar where a grip
        normally holds it."""
        site = data.site(self._holder_site)
        rot = site.xmat.reshape(3, 3)
        port = site.xpos + rot @ np.array([REACH, 0.0, -BAR_TOP])
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, rot.ravel())
        return {"socket": np.concatenate([port, quat])}

    def lowest_contact(self) -> float:
        """The plug tip on the port floor with the socket held at its lowest start."""
        return 0.13 + BAR_TOP - DEPTH + PLUG_LENGTH

    def plug_tip(self, data) -> np.ndarray:
        site = data.site(self._site)
        return site.xpos + site.xmat.reshape(3, 3)[:, 2] * PLUG_LENGTH

    def tip_in_socket(self, data) -> np.ndarray:
        """The plug tip in the socket's frame (x along the bar, z into the port), m."""
        rot = data.xmat[self._socket].reshape(3, 3)
        return rot.T @ (self.plug_tip(data) - data.xpos[self._socket])

    def success(self, model, data) -> bool:
        x, y, z = self.tip_in_socket(data)
        inside = abs(x) < PLUG_HALF[0] + CLEARANCE and abs(y) < PLUG_HALF[1] + CLEARANCE
        return bool(inside and z > SUCCESS_DEPTH and not self.damaged())
