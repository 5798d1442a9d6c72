"""Plug removal (bimanual): a plug sits in a socket of a power strip lying loose on the table; arm
a0_ holds the strip down with a rubber pad while arm a1_ grips the plug and pulls it out.

The strip slides and lifts freely (no rotation: it stays flat) on the table, held by its weight and
its friction; the plug rides a guide straight up out of its socket (its cable) against a hidden
retention force over its first CATCH_TRAVEL (the contacts' grip), then the pins' light friction.
Hidden, only contact reveals it: the retention force, the strip's mass and its friction on the
table. A pull the holder does not answer lifts the strip off the table with the plug, so the holder
has to press as hard as the plug resists (what the pulling hand feels), less the strip's weight.
Success: the plug out of the socket and lifted to LIFTED above its seat, the strip never displaced
more than MAX_DISPLACEMENT, no force at DAMAGE_N.

Damage: DAMAGE_N on either hand: IEC 60884-1 bounds the withdrawal force of a household plug at
about 40 N; pulling harder strains the socket's contacts (and the strip's housing). Time limit 12 s.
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

STRIP_HALF = (0.03, 0.16, 0.0175)  # power strip box half extents (x, y along its length, z), m
PLUG_Y, HOLD_Y = 0.09, -0.09  # plug socket and holding spot along the strip (strip frame), m
PLUG_HALF = (
    0.022,
    0.012,
    0.0125,
)  # the plug body above the strip (its 44 mm side between the fingers, world x)
PAD_HALF = (0.02, 0.02, 0.006)  # holder's rubber pad below its TCP
PAD_DROP = 0.016  # pad face below the holder's TCP, m
GRIP_DEPTH = 0.012  # the puller's TCP below the plug top when gripping, m
CATCH_TRAVEL = 0.004  # retention acts over the first 4 mm, m
PINS_OUT = 0.015  # the pins clear the socket at this rise, m
LIFTED = 0.04  # success: plug risen this far, m
RETENTION = (8.0, 20.0)  # hidden retention force range, N
MASS = (0.3, 0.6)  # hidden strip mass range, kg
MU = (0.2, 0.5)  # hidden strip-table friction range
MAX_DISPLACEMENT = 0.005  # m
DAMAGE_N = 40.0
GRIP_OPENING = 0.6  # the puller's fingers open around the plug (inner gap 27 mm)
HAND_ROT = rot_z(np.pi / 2) @ DOWN  # fingers close along world x; hands thin along y


@register
class PlugRemoval(BimanualTask):
    name = "plug_removal"
    instruction = "hold the power strip down and pull out the plug"
    time_limit = 12.0
    damage_limit_n = DAMAGE_N

    def fragment(self) -> TaskFragment:
        holder, puller = ARMS
        world = f'contype="{panda.WORLD_CONTYPE}" conaffinity="{panda.WORLD_CONAFFINITY}"'
        arms_only = f'contype="0" conaffinity="{holder.contype | puller.contype}"'
        plug = (
            f'<body name="plug" pos="0 {PLUG_Y} {2 * STRIP_HALF[2]}"><joint name="plug" '
            'type="slide" axis="0 0 1" range="0 0.1" damping="1" frictionloss="1" '
            'solreflimit="0.002 1" solimplimit="0.95 0.99 0.001"/><geom name="plug" type="box" '
            f'pos="0 0 {PLUG_HALF[2]}" size="{panda._fmt(PLUG_HALF)}" mass="0.05" friction="1.0 '
            f'0.005 0.0001" rgba="0.95 0.95 0.95 1" {arms_only}/></body>'
        )
        strip = (
            '<body name="strip" pos="0.5 0 0">'
            + "".join(
                f'<joint name="strip_{a}" type="slide" axis="{v}" damping="0.5"/>'
                for a, v in (("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1"))
            )
            + f'<geom name="strip" type="box" pos="0 0 {STRIP_HALF[2]}" '
            f'size="{panda._fmt(STRIP_HALF)}" mass="0.4" friction="0.3 0.005 0.0001" '
            f'solref="0.02 1" rgba="0.2 0.2 0.22 1" {world}/>{plug}</body>'
        )
        pad = (
            f'<geom name="pad" type="box" pos="0 0 {panda.TCP_OFFSET + PAD_DROP - PAD_HALF[2]}" '
            f'size="{panda._fmt(PAD_HALF)}" friction="1.0 0.005 0.0001" solref="0.01 1" rgba="0.1 '
            '0.1 0.1 1" '
            f"{holder.tool_bits}/>"
        )
        return TaskFragment(worldbody=strip, tools={holder.prefix: pad})

    def bind(self, model: mujoco.MjModel) -> None:
        super().bind(model)
        self._strip = model.body("strip").id
        self._strip_geom = model.geom("strip").id
        self._strip_qpos = np.array([model.joint(f"strip_{a}").qposadr[0] for a in "xyz"])
        joint = model.joint("plug")
        self._plug_dof, self._plug_qpos = joint.dofadr[0], joint.qposadr[0]

    def sample(self, rng: np.random.Generator) -> EpisodeParams:
        return EpisodeParams(
            visible={
                "strip_x": float(rng.uniform(0.46, 0.54)),
                "strip_y": float(rng.uniform(-0.02, 0.02)),
                "start_dx": float(rng.uniform(-0.03, 0.03)),
                "start_dy": float(rng.uniform(-0.02, 0.02)),
            },
            hidden={
                "retention": float(rng.uniform(*RETENTION)),
                "mass": float(rng.uniform(*MASS)),
                "mu": float(rng.uniform(*MU)),
            },
        )

    def apply(self, model, data, params) -> None:
        v, h = params.visible, params.hidden
        model.body_pos[self._strip] = (v["strip_x"], v["strip_y"], 0.0)
        model.body_mass[self._strip] = h["mass"]
        model.geom_friction[self._strip_geom, 0] = h["mu"]
        data.qfrc_applied[self._plug_dof] = -h["retention"]

    def start_pose(self, params) -> StartPose:
        v = params.visible
        strip = np.array([v["strip_x"], v["strip_y"], 0.0])
        top = 2 * STRIP_HALF[2]
        holder = strip + np.array([v["start_dx"], HOLD_Y, top + PAD_DROP + 0.06])
        puller = strip + np.array(
            [v["start_dx"], PLUG_Y + v["start_dy"], top + 2 * PLUG_HALF[2] + 0.08]
        )
        pos = np.stack([self.to_base(ARMS[0], holder), self.to_base(ARMS[1], puller)])
        return StartPose(pos, np.stack([HAND_ROT, HAND_ROT]), np.array([0.0, GRIP_OPENING]))

    def objects(self, model, data) -> dict[str, np.ndarray]:
        """The strip (centre of its top face) and the plug (centre of its top) as the cameras see
        them at the start."""
        v = self.params.visible
        top = 2 * STRIP_HALF[2]
        return {
            "strip": np.array([v["strip_x"], v["strip_y"], top, 1.0, 0.0, 0.0, 0.0]),
            "plug": np.array(
                [v["strip_x"], v["strip_y"] + PLUG_Y, top + 2 * PLUG_HALF[2], 1.0, 0.0, 0.0, 0.0]
            ),
        }

    def lowest_contact(self) -> float:
        """The holder's TCP with its pad on the strip (the puller grips higher)."""
        return 2 * STRIP_HALF[2] + PAD_DROP

    def reset_progress(self) -> None:
        super().reset_progress()
        self.max_displacement = 0.0

    def rise(self, data) -> float:
        """How far the plug has risen out of its seat, m."""
        return float(data.qpos[self._plug_qpos])

    def displacement(self, data) -> float:
        return float(np.linalg.norm(data.qpos[self._strip_qpos]))

    def update(self, model, data, contact_wrench) -> None:
        super().update(model, data, contact_wrench)
        self.max_displacement = max(self.max_displacement, self.displacement(data))
        data.qfrc_applied[self._plug_dof] = (
            -self.params.hidden["retention"] if self.rise(data) < CATCH_TRAVEL else 0.0
        )

    def failed(self, model, data) -> bool:
        return self.damaged() or self.max_displacement > MAX_DISPLACEMENT

    def success(self, model, data) -> bool:
        return bool(
            self.rise(data) >= LIFTED
            and self.max_displacement <= MAX_DISPLACEMENT
            and not self.damaged()
        )
