"""Button pressing: press a spring-loaded push button on a panel until it clicks, then let go.

The cap slides on a vertical joint against a preloaded spring and bottoms out on a hard stop
OVERTRAVEL past the click point. Hidden per episode, and revealed only by contact: the spring
stiffness (700..2100 N/m), the travel to the click (1.5..4 mm) and the panel height (+-5 mm).
A press to a fixed depth therefore under-presses a stiff, deep or low button. Success needs the
click at some point, a release afterwards (cap back at rest, finger off it) and a peak contact force
below DAMAGE_N throughout: a panel push button is rated for about that much before it breaks.
"""

from __future__ import annotations

import mujoco
import numpy as np

from sim import panda
from sim.geometry import DOWN
from sim.scene import TaskFragment
from sim.tasks import register
from sim.tasks.base import FINGERTIP, EpisodeParams, StartPose, Task

PANEL_TOP = 0.04  # nominal panel top above the table, m
PANEL_HALF = (0.04, 0.05, 0.035)  # panel box half extents; its bottom stays hidden inside the table
CAP_RADIUS = 0.012
CAP_HALF_HEIGHT = 0.005
CAP_PROTRUSION = 0.008  # cap top above the panel top at rest
CAP_TOP = PANEL_TOP + CAP_PROTRUSION  # nominal cap top above the table
STIFFNESS = (700.0, 2100.0)  # spring rate range, N/m
NOMINAL_STIFFNESS = float(np.sqrt(STIFFNESS[0] * STIFFNESS[1]))
CLICK = (0.0015, 0.004)  # travel to the click point range, m
NOMINAL_CLICK = sum(CLICK) / 2
OVERTRAVEL = 0.0005  # hard stop beyond the click point, m
PRELOAD = 0.001  # spring compression at rest, m
PANEL_OFFSET = 0.005  # hidden panel height offset bound, m
DAMAGE_N = 25.0  # peak contact force that breaks the button, N
RELEASED = 0.0005  # cap travel below which the button counts as back at rest, m


@register
class ButtonPressing(Task):
    name = "button_pressing"
    damage_limit_n = DAMAGE_N
    instruction = "press the button"
    time_limit = 10.0

    def fragment(self) -> TaskFragment:
        world = f'contype="{panda.WORLD_CONTYPE}" conaffinity="{panda.WORLD_CONAFFINITY}"'
        # The joint guides the cap through its hole in the panel, so it collides with the arm only.
        cap = f'contype="0" conaffinity="{panda.ARM_CONTYPE}"'
        button = (
            f'<body name="button" pos="0 0 {PANEL_TOP}"><joint name="button" type="slide" axis="0 '
            f'0 1" range="{-(NOMINAL_CLICK + OVERTRAVEL)} 0" stiffness="{NOMINAL_STIFFNESS}" '
            f'springref="{PRELOAD}" damping="1.0" solreflimit="0.002 1" solimplimit="0.95 0.99 '
            f'0.001"/><geom name="button_cap" type="cylinder" size="{CAP_RADIUS} '
            f'{CAP_HALF_HEIGHT}" pos="0 0 {CAP_PROTRUSION - CAP_HALF_HEIGHT}" mass="0.03" '
            f'friction="0.8 0.005 0.0001" rgba="0.8 0.1 0.1 1" {cap}/></body>'
        )
        panel = (
            '<body name="panel" pos="0.5 0 0"><geom name="panel" type="box" pos="0 0 '
            f'{PANEL_TOP - PANEL_HALF[2]}" size="{panda._fmt(PANEL_HALF)}" rgba="0.25 0.25 0.28 '
            f'1" {world}/>{button}</body>'
        )
        return TaskFragment(worldbody=panel)

    def bind(self, model: mujoco.MjModel) -> None:
        self._panel = model.body("panel").id
        self._joint = model.joint("button").id
        self._qadr = model.jnt_qposadr[self._joint]
        self._cap = model.geom("button_cap").id

    def sample(self, rng: np.random.Generator) -> EpisodeParams:
        return EpisodeParams(
            visible={
                "button_x": float(rng.uniform(0.45, 0.58)),
                "button_y": float(rng.uniform(-0.12, 0.12)),
                "start_dx": float(rng.uniform(-0.05, 0.05)),
                "start_dy": float(rng.uniform(-0.05, 0.05)),
            },
            hidden={
                "stiffness": float(np.exp(rng.uniform(*np.log(STIFFNESS)))),
                "click": float(rng.uniform(*CLICK)),
                "panel_offset": float(rng.uniform(-PANEL_OFFSET, PANEL_OFFSET)),
            },
        )

    def apply(self, model, data, params) -> None:
        v, h = params.visible, params.hidden
        model.body_pos[self._panel] = (v["button_x"], v["button_y"], h["panel_offset"])
        model.jnt_stiffness[self._joint] = h["stiffness"]
        model.jnt_range[self._joint] = (-(h["click"] + OVERTRAVEL), 0.0)
        model.qpos_spring[self._qadr] = PRELOAD

    def start_pose(self, params) -> StartPose:
        v = params.visible
        pos = np.array([v["button_x"] + v["start_dx"], v["button_y"] + v["start_dy"], 0.16])
        return StartPose(pos[None], DOWN[None], np.zeros(1))

    def objects(self, model, data) -> dict[str, np.ndarray]:
        v = self.params.visible
        return {"button": np.array([v["button_x"], v["button_y"], CAP_TOP, 1.0, 0.0, 0.0, 0.0])}

    def lowest_contact(self) -> float:
        """The fingertips on the cap at its hard stop, the panel at its lowest."""
        return PANEL_TOP - PANEL_OFFSET + CAP_PROTRUSION - CLICK[1] - OVERTRAVEL + FINGERTIP

    def travel(self, data: mujoco.MjData) -> float:
        """How far the cap is pushed in from rest, m."""
        return float(-data.qpos[self._qadr])

    def touched(self, data: mujoco.MjData) -> bool:
        """Whether anything touches the cap."""
        if data.ncon == 0:
            return False
        contacts = data.contact
        return bool(((contacts.geom1 == self._cap) | (contacts.geom2 == self._cap)).any())

    def reset_progress(self) -> None:
        super().reset_progress()
        self.clicked = False

    def update(self, model, data, contact_wrench) -> None:
        super().update(model, data, contact_wrench)
        self.clicked |= self.travel(data) >= self.params.hidden["click"]

    def success(self, model, data) -> bool:
        released = self.travel(data) < RELEASED and not self.touched(data)
        return bool(self.clicked and released and not self.damaged())
