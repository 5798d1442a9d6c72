"""Drawer opening (bimanual): a drawer cabinet stands loose on a slippery surface; arm a0_ braces
the cabinet front with a rubber pad while arm a1_ hooks the drawer's bar handle with a peg and
pulls the drawer open.

The cabinet slides (x and y; its wide feet keep it from turning) against dry friction mu * m * g
with its mass and the surface friction hidden, and the drawer resists with hidden dry friction plus
a catch that holds it shut until pulled with a hidden break-away force. Whatever the pull does not
match on the brace moves the cabinet: too little brace and it follows the drawer, too much and it is
pushed away. The cameras also place the cabinet front only to within FRONT_OFFSET (hidden), so a
brace pressed to a planned depth either misses or shoves. Only the felt forces (the puller's
resistance, the brace's own press) tell how hard to brace. Success: the drawer open SUCCESS_OPEN
with the cabinet never displaced more than MAX_DISPLACEMENT from where it stood, and no
contact force at DAMAGE_N.

Damage: DAMAGE_N on either hand: a drawer bar handle screwed into chipboard tears out at about 40 N
(cabinet_opening's limit, for the same fitting). Time limit 15 s.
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

DEPTH, HALF_WIDTH, HEIGHT = (
    0.30,
    0.20,
    0.18,
)  # cabinet carcass, m; its front face is the cabinet frame's x = 0
DRAWER_Y, DRAWER_HALF_WIDTH, DRAWER_LOW = (
    0.09,
    0.075,
    0.10,
)  # drawer front centre (cabinet y), half width, bottom
FRONT = 0.018  # drawer front panel thickness (it stands proud of the carcass)
BAR_Z, BAR_RADIUS, BAR_HALF = 0.14, 0.006, 0.05  # handle bar (along y): height, radius, half length
STANDOFF = 0.045  # bar axis in front of the drawer front, m
BRACE_Y, BRACE_Z = -0.10, 0.07  # where the pad braces the carcass front (cabinet frame), m
PAD_REACH = 0.04  # the pad's face ahead of the brace TCP (world +x), m
PAD_DROP = 0.08  # the pad's centre below the brace TCP, m
PEG_DROP = 0.065  # the peg's bottom below the puller TCP, m
MASS = (3.0, 10.0)  # hidden cabinet mass range, kg
MU = (0.05, 0.1)  # hidden surface friction coefficient range
DRAWER_FRICTION = (3.0, 9.0)  # hidden drawer dry friction range, N
CATCH = (
    2.0,
    10.0,
)  # hidden catch break-away force range (over the first CATCH_TRAVEL of opening), N
CATCH_TRAVEL = 0.005
FRONT_OFFSET = 0.004  # hidden cabinet x offset bound from what the cameras see, m
SUCCESS_OPEN = 0.10  # m
MAX_DISPLACEMENT = 0.005  # m
DAMAGE_N = 40.0
HAND_ROT = rot_z(np.pi / 2) @ DOWN  # fingers close along world x: the hands are thin along y
G = 9.81


@register
class DrawerOpening(BimanualTask):
    name = "drawer_opening"
    instruction = "hold the cabinet and open the drawer"
    time_limit = 15.0
    damage_limit_n = DAMAGE_N

    def fragment(self) -> TaskFragment:
        brace, puller = ARMS
        # the carcass touches the hands only
        arms_only = f'contype="0" conaffinity="{brace.contype | puller.contype}"'
        carcass = (
            f'<geom name="carcass" type="box" pos="{DEPTH / 2} 0 {HEIGHT / 2 + 0.001}" '
            f'size="{DEPTH / 2} {HALF_WIDTH} {HEIGHT / 2 - 0.001}" friction="0.8 0.005 0.0001" '
            f'rgba="0.6 0.55 0.5 1" {arms_only}/>'
        )
        metal = f'{arms_only} friction="0.3 0.005 0.0001" rgba="0.75 0.75 0.78 1"'
        front_half_z = (HEIGHT - DRAWER_LOW) / 2
        bar_x = -FRONT - STANDOFF
        drawer = (
            f'<body name="drawer" pos="0 {DRAWER_Y} 0"><joint name="drawer" type="slide" axis="-1 '
            f'0 0" range="0 0.2" damping="2" frictionloss="5"/><inertial pos="{DEPTH / 2 - FRONT} '
            f'0 {DRAWER_LOW + front_half_z}" mass="1.0" diaginertia="0.01 0.01 0.01"/><geom '
            f'name="drawer_front" type="box" pos="{-FRONT / 2} 0 {DRAWER_LOW + front_half_z}" '
            f'size="{FRONT / 2} {DRAWER_HALF_WIDTH} {front_half_z - 0.001}" rgba="0.85 0.8 0.7 1" '
            f'{arms_only}/><geom name="handle" type="capsule" fromto="{bar_x} {-BAR_HALF} {BAR_Z} '
            f'{bar_x} {BAR_HALF} {BAR_Z}" size="{BAR_RADIUS}" {metal}/>'
            + "".join(
                f'<geom type="box" pos="{(bar_x - FRONT) / 2} {y} {BAR_Z}" size="{(STANDOFF) / 2} '
                '0.004 0.004" '
                f"{metal}/>"
                for y in (-BAR_HALF, BAR_HALF)
            )
            + "</body>"
        )
        cabinet = (
            f'<body name="cabinet" pos="0.6 0 0">'
            f'<joint name="cabinet_x" type="slide" axis="1 0 0" damping="1"/>'
            f'<joint name="cabinet_y" type="slide" axis="0 1 0" damping="1"/>'
            f'<inertial pos="{DEPTH / 2} 0 {HEIGHT / 2}" mass="6" diaginertia="0.1 0.1 0.1"/>'
            f"{carcass}{drawer}</body>"
        )
        rubber = (
            f'{brace.tool_bits} friction="1.0 0.005 0.0001" solref="0.01 1" solimp="0.95 '
            '0.99 0.001"'
        )
        # Brace hand frame: hand x = world y, hand y = world x, z down.
        pad = (
            f'<geom type="box" pos="0 0.01 {panda.TCP_OFFSET + PAD_DROP / 2}" size="0.008 0.008 '
            f'{PAD_DROP / 2}" rgba="0.3 0.3 0.3 1" {brace.tool_bits}/><geom name="pad" type="box" '
            f'pos="0 {PAD_REACH - 0.01} {panda.TCP_OFFSET + PAD_DROP}" size="0.03 0.01 0.015" '
            f'rgba="0.1 0.1 0.1 1" {rubber}/>'
        )
        peg = (
            f'<geom name="peg" type="box" pos="0 0 {panda.TCP_OFFSET + PEG_DROP / 2 - 0.003}" '
            f'size="0.012 0.005 {PEG_DROP / 2 + 0.003}" friction="0.3 0.005 0.0001" rgba="0.2 '
            '0.3 0.7 1" '
            f"{puller.tool_bits}/>"
        )
        return TaskFragment(worldbody=cabinet, tools={brace.prefix: pad, puller.prefix: peg})

    def bind(self, model: mujoco.MjModel) -> None:
        super().bind(model)
        self._cabinet = model.body("cabinet").id
        self._cab_dofs = np.array([model.joint(n).dofadr[0] for n in ("cabinet_x", "cabinet_y")])
        self._cab_qpos = np.array([model.joint(n).qposadr[0] for n in ("cabinet_x", "cabinet_y")])
        joint = model.joint("drawer")
        self._drawer_dof, self._drawer_qpos = joint.dofadr[0], joint.qposadr[0]
        self._base_inertia = model.body_inertia[self._cabinet].copy()

    def sample(self, rng: np.random.Generator) -> EpisodeParams:
        return EpisodeParams(
            visible={
                "cabinet_x": float(rng.uniform(0.58, 0.63)),
                "cabinet_y": float(rng.uniform(-0.02, 0.02)),
                "start_dx": float(rng.uniform(-0.03, 0.03)),
                "start_dy": float(rng.uniform(-0.02, 0.02)),
            },
            hidden={
                "mass": float(rng.uniform(*MASS)),
                "mu": float(rng.uniform(*MU)),
                "drawer_friction": float(rng.uniform(*DRAWER_FRICTION)),
                "catch": float(rng.uniform(*CATCH)),
                "front_offset": float(rng.uniform(-FRONT_OFFSET, FRONT_OFFSET)),
            },
        )

    def apply(self, model, data, params) -> None:
        v, h = params.visible, params.hidden
        model.body_pos[self._cabinet] = (v["cabinet_x"] + h["front_offset"], v["cabinet_y"], 0.0)
        model.body_mass[self._cabinet] = h["mass"]
        model.body_inertia[self._cabinet] = self._base_inertia * h["mass"] / 6.0
        # the drawer's weight included
        model.dof_frictionloss[self._cab_dofs] = h["mu"] * (h["mass"] + 1.0) * G
        model.dof_frictionloss[self._drawer_dof] = h["drawer_friction"]
        data.qfrc_applied[self._drawer_dof] = -h["catch"]

    def start_pose(self, params) -> StartPose:
        v = params.visible
        front = np.array([v["cabinet_x"], v["cabinet_y"], 0.0])
        brace = front + np.array(
            [-PAD_REACH - 0.04 + v["start_dx"], BRACE_Y, BRACE_Z + PAD_DROP + 0.03]
        )
        pull = front + np.array(
            [
                -FRONT - STANDOFF + BAR_RADIUS - 0.03 + v["start_dx"],
                DRAWER_Y + v["start_dy"],
                BAR_Z + PEG_DROP + 0.06,
            ]
        )
        pos = np.stack([self.to_base(ARMS[0], brace), self.to_base(ARMS[1], pull)])
        return StartPose(pos, np.stack([HAND_ROT, HAND_ROT]), np.zeros(2))

    def objects(self, model, data) -> dict[str, np.ndarray]:
        """The cabinet front (centre of its bottom edge) and the handle bar as the cameras see
        them at the start."""
        v = self.params.visible
        front = np.array([v["cabinet_x"], v["cabinet_y"], 0.0])
        return {
            "cabinet": np.array([*front, 1.0, 0.0, 0.0, 0.0]),
            "handle": np.array(
                [*(front + (-FRONT - STANDOFF, DRAWER_Y, BAR_Z)), 1.0, 0.0, 0.0, 0.0]
            ),
        }

    def lowest_contact(self) -> float:
        """The brace TCP with the pad on the carcass front (the peg in the handle sits higher)."""
        return BRACE_Z + PAD_DROP

    def reset_progress(self) -> None:
        super().reset_progress()
        self.max_displacement = 0.0

    def opening(self, data) -> float:
        return float(data.qpos[self._drawer_qpos])

    def displacement(self, data) -> float:
        return float(np.linalg.norm(data.qpos[self._cab_qpos]))

    def update(self, model, data, contact_wrench) -> None:
        super().update(model, data, contact_wrench)
        self.max_displacement = max(self.max_displacement, self.displacement(data))
        # The catch: a closing force over the first CATCH_TRAVEL of the drawer's travel (acts
        # between drawer and carcass).
        data.qfrc_applied[self._drawer_dof] = (
            -self.params.hidden["catch"] if self.opening(data) < CATCH_TRAVEL else 0.0
        )

    def failed(self, model, data) -> bool:
        return self.damaged() or self.max_displacement > MAX_DISPLACEMENT

    def success(self, model, data) -> bool:
        return bool(
            self.opening(data) >= SUCCESS_OPEN
            and self.max_displacement <= MAX_DISPLACEMENT
            and not self.damaged()
        )
