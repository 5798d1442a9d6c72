"""Object flipping: tip an upright object over onto its side by pushing it against a stopper ledge.

The object stands with its front face against a 3 mm ledge on the table, so a push high on its
back face pivots it over its front bottom edge instead of sliding it. Hidden per episode, and
revealed only by contact: the mass (a factor of 5), the mass distribution (unseen contents that
settle low and, in the box, off centre: the tipping point moves between about 23 and 49 deg),
the friction of all its contacts and +-3 mm of every dimension. Past the tipping point the object
falls onto its front side by itself; short of it, it falls back. Success: it rests (settled) on
that side, tilted 90 +- 15 deg toward +x, within PLACE_TOLERANCE of where a clean tip lands it,
with the peak contact force below DAMAGE_N (a cardboard box dents at about that force).
`failed` ends an episode that threw the object past 135 deg or off the table, or damaged it.

Variant `unseen`: an upright can (a cylinder, taller than the box) instead of the box.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from sim import panda
from sim.geometry import DOWN, clip, norm
from sim.scene import TaskFragment
from sim.tasks import register
from sim.tasks.base import FINGERTIP, EpisodeParams, StartPose, Task

LEDGE_HALF = (0.004, 0.09, 0.0015)  # stopper ledge half extents (x, y, z), m
SIZE_RANGE = 0.003  # hidden size deviation bound per dimension, m
MASS = (0.3, 1.5)  # kg
FRICTION = (0.4, 1.0)
DAMAGE_N = 30.0
TILT_TOLERANCE = np.deg2rad(15.0)
PLACE_TOLERANCE = 0.03  # m, resting centre from where a clean tip lands it
SETTLED_SPEED = 0.01  # m/s of the centre, and of a point 10 cm off it from spinning


@dataclass(frozen=True)
class Shape:
    """Nominal object: MuJoCo geom type, depth along the push (x), width (y) and height, m, and the
    hidden centre-of-mass shift ranges along the depth (+ toward the ledge) and the height, as
    fractions of them (contents settle low; a can's stay on its axis, or it
    would roll once down)."""

    geom: str
    depth: float
    width: float
    height: float
    com_x: tuple[float, float]
    com_z: tuple[float, float]

    def geom_size(self, depth: float, width: float, height: float) -> tuple[float, ...]:
        if self.geom == "cylinder":
            return (depth / 2, height / 2, 0.0)
        return (depth / 2, width / 2, height / 2)


SHAPES = {
    "default": Shape("box", 0.06, 0.08, 0.10, com_x=(-0.15, 0.15), com_z=(-0.15, 0.0)),
    "unseen": Shape("cylinder", 0.07, 0.07, 0.12, com_x=(0.0, 0.0), com_z=(-0.25, 0.0)),
}


@register
class ObjectFlipping(Task):
    name = "object_flipping"
    damage_limit_n = DAMAGE_N
    instruction = "flip the object onto its side"
    time_limit = 12.0
    variants = ("default", "unseen")

    @property
    def shape(self) -> Shape:
        return SHAPES[self.variant]

    def fragment(self) -> TaskFragment:
        world = f'contype="{panda.WORLD_CONTYPE}" conaffinity="{panda.WORLD_CONAFFINITY}"'
        sh = self.shape
        size = panda._fmt(sh.geom_size(sh.depth, sh.width, sh.height))
        # priority: the object's (hidden) friction governs all its contacts, fingertips included;
        # its soft contact (cardboard) keeps impacts to a few newtons.
        # The explicit inertial sits off the body origin so MuJoCo does not compile the body as
        # "same frame" (which would ignore the per-episode centre-of-mass shift written in `apply`).
        inertia = panda._fmt(0.5 * self._unit_inertia(sh.depth, sh.width, sh.height))
        obj = (
            f'<body name="object" pos="0.5 0 {sh.height / 2}"><freejoint name="object"/>'
            f'<inertial pos="0 0 -0.001" mass="0.5" diaginertia="{inertia}"/>'
            f'<geom name="object" type="{sh.geom}" size="{size}" priority="1" condim="4" '
            f'friction="0.7 0.005 0.0001" solref="0.01 1" rgba="0.85 0.55 0.2 1" {world}/></body>'
        )
        ledge = (
            f'<body name="ledge" pos="0.5 0 0"><geom name="ledge" type="box" pos="{LEDGE_HALF[0]} '
            f'0 {LEDGE_HALF[2]}" size="{panda._fmt(LEDGE_HALF)}" rgba="0.3 0.3 0.35 1" '
            f"{world}/></body>"
        )
        return TaskFragment(worldbody=ledge + obj)

    def bind(self, model: mujoco.MjModel) -> None:
        self._body = model.body("object").id
        self._geom = model.geom("object").id
        self._ledge = model.body("ledge").id
        self._qadr = model.jnt_qposadr[model.joint("object").id]
        self._dof = model.jnt_dofadr[model.joint("object").id]

    def sample(self, rng: np.random.Generator) -> EpisodeParams:
        size = rng.uniform(-SIZE_RANGE, SIZE_RANGE, 3)
        return EpisodeParams(
            visible={
                "ledge_x": float(rng.uniform(0.52, 0.58)),
                "object_y": float(rng.uniform(-0.1, 0.1)),
                "start_dx": float(rng.uniform(-0.04, 0.04)),
                "start_dy": float(rng.uniform(-0.04, 0.04)),
            },
            hidden={
                "mass": float(rng.uniform(*MASS)),
                "friction": float(rng.uniform(*FRICTION)),
                "com_x": float(rng.uniform(*self.shape.com_x)),
                "com_z": float(rng.uniform(*self.shape.com_z)),
                "d_depth": float(size[0]),
                "d_width": float(size[1]),
                "d_height": float(size[2]),
            },
        )

    def dims(self, hidden: dict[str, float]) -> tuple[float, float, float]:
        """True depth, width and height of this episode's object, m."""
        sh = self.shape
        depth, width = sh.depth + hidden["d_depth"], sh.width + hidden["d_width"]
        if sh.geom == "cylinder":
            width = depth
        return depth, width, sh.height + hidden["d_height"]

    def apply(self, model, data, params) -> None:
        v, h = params.visible, params.hidden
        depth, width, height = self.dims(h)
        model.body_pos[self._ledge] = (v["ledge_x"], v["object_y"], 0.0)
        model.geom_size[self._geom] = self.shape.geom_size(depth, width, height)
        model.geom_friction[self._geom, 0] = h["friction"]
        model.body_mass[self._body] = h["mass"]
        model.body_ipos[self._body] = (h["com_x"] * depth, 0.0, h["com_z"] * height)
        model.body_inertia[self._body] = h["mass"] * self._unit_inertia(depth, width, height)
        # the contact solver's mass scaling must follow the new inertia
        mujoco.mj_setConst(model, data)
        # Standing upright with its front face against the ledge's back face.
        data.qpos[self._qadr : self._qadr + 7] = (
            v["ledge_x"] - depth / 2,
            v["object_y"],
            height / 2,
            1,
            0,
            0,
            0,
        )

    def _unit_inertia(self, depth: float, width: float, height: float) -> np.ndarray:
        """Principal inertia per kg of a solid object of these dimensions about its centre."""
        if self.shape.geom == "cylinder":
            r2 = (depth / 2) ** 2
            side = r2 / 4 + height**2 / 12
            return np.array([side, side, r2 / 2])
        return np.array([width**2 + height**2, depth**2 + height**2, depth**2 + width**2]) / 12

    def start_pose(self, params) -> StartPose:
        v = params.visible
        pos = np.array(
            [
                v["ledge_x"] - self.shape.depth - 0.06 + v["start_dx"],
                v["object_y"] + v["start_dy"],
                0.22,
            ]
        )
        return StartPose(pos[None], DOWN[None], np.zeros(1))

    def lowest_contact(self) -> float:
        """The fingertips halfway up the smallest object's back face: a push tips it
        from the upper half."""
        return (self.shape.height - SIZE_RANGE) / 2 + FINGERTIP

    def objects(self, model, data) -> dict[str, np.ndarray]:
        """The upright object's centre as seen at the start, and the ledge's back
        edge on the table."""
        v, sh = self.params.visible, self.shape
        return {
            "object": np.array(
                [v["ledge_x"] - sh.depth / 2, v["object_y"], sh.height / 2, 1.0, 0.0, 0.0, 0.0]
            ),
            "ledge": np.array([v["ledge_x"], v["object_y"], 0.0, 1.0, 0.0, 0.0, 0.0]),
        }

    def tilt(self, data: mujoco.MjData) -> float:
        """Angle between the object's up axis and the world's, rad."""
        return float(np.arccos(clip(float(data.xmat[self._body, 8]), -1.0, 1.0)))

    def landing(self) -> np.ndarray:
        """(2,) where a clean tip about the ledge puts the object's centre on the table."""
        v = self.params.visible
        _, _, height = self.dims(self.params.hidden)
        return np.array([v["ledge_x"] + height / 2, v["object_y"]])

    def success(self, model, data) -> bool:
        # Each test only when the ones before it hold (they read the state and change nothing).
        up_x = data.xmat[self._body, 2]  # the object's up axis, world x
        if not (abs(self.tilt(data) - np.pi / 2) < TILT_TOLERANCE and up_x > 0.0):
            return False  # not on its side
        if not norm(data.xpos[self._body, :2] - self.landing()) < PLACE_TOLERANCE:
            return False  # not placed
        vel = data.qvel[self._dof : self._dof + 6]
        settled = norm(vel[:3]) < SETTLED_SPEED and 0.1 * norm(vel[3:]) < SETTLED_SPEED
        return bool(settled and not self.damaged())

    def failed(self, model, data) -> bool:
        thrown = self.tilt(data) > np.deg2rad(135.0) or data.xpos[self._body][2] < -0.02
        return bool(thrown or self.damaged())
