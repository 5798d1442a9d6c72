"""Object flipping expert: lower the closed fingertips behind the seen object, advance until they
touch its back face, then push it over the stopper ledge while feeling the resistance.

The resistance rises while the object pivots up against gravity and fades toward zero as its
centre of mass nears the pivot; where that happens depends on the unseen contents, and how hard
it is on the mass. All thresholds are fractions of the peak felt on this object, so heavy and
light ones are judged on their own scale. The fingertips ride up the tilting back face when it
lifts them (pressing down behind the pivot would hold the object back), the push slows once the
resistance has mostly faded, and when it has stayed gone for a moment the object is balancing
or already falling: the expert pushes on until it has left the fingertips, then pulls back.
Blind, it feels neither contact nor tipping and pushes the distance that tips an object with a
centred mass (plus a margin), which leaves a heavy, sticky or back-heavy one standing.
"""

from __future__ import annotations

import numpy as np

from sim.env import Command
from sim.experts import register
from sim.experts.base import DT, Expert, move_toward
from sim.geometry import DOWN, clip

FINGER_HALF = 0.009  # closed fingertips' half thickness along the push (hand x), m
PUSH_HEIGHT = 0.75  # fingertip height as a fraction of the seen object height
CONTACT_N = 0.5  # resistance that means the fingertips touch the object
TIPPED = 0.08  # resistance below this fraction of its peak (or below ZERO_N) ...
ZERO_N = 0.2
# ... for this long (longer than a light object rocking off the fingertips): it balances or falls
TIPPED_S = 0.25
EASE = 0.2  # below this fraction of the peak the push slows down
PUSH_SPEED, EASE_SPEED, NUDGE_SPEED = 0.02, 0.012, 0.01  # m/s
MAX_PUSH = 0.11  # longest push past the contact, m
NUDGE = 0.02  # m pushed on without feeling the object before letting it fall
# the blind push goes this far past the tipping angle of a centred mass
TIP_MARGIN = np.deg2rad(10.0)
RIDE_GAIN = 0.002  # m/s of rise per N of upward force on the fingertips ...
RIDE_N = 0.5  # ... above this force; below it they sink back at SINK_SPEED
SINK_SPEED = 0.005  # m/s
MAX_RIDE = 0.03  # m above the planned push height
FORCE_TAU = 0.05  # s, low-pass of the measured force


def push_to_tip(depth: float, push_z: float, angle: float) -> float:
    """Horizontal travel of a pusher at height push_z that rotates an object of this depth about its
    front bottom edge by `angle`, m (while the pusher still touches the back face)."""
    c, s = np.cos(angle), np.sin(angle)
    return depth - depth * c + (push_z - depth * s) * s / c


def seen_depth(obs: dict) -> float:
    """Seen depth of the object along the push: twice the gap between its centre and the ledge."""
    return 2.0 * float(obs["objects"]["ledge"][0] - obs["objects"]["object"][0])


@register("object_flipping")
class ObjectFlippingExpert(Expert):
    def start(self, obs):
        obj = obs["objects"]["object"][:3] + self.style.pose_noise * np.array([1, 1, 0])
        depth, height = seen_depth(obs), 2 * obj[2]
        self.back_x, self.y = obj[0] - depth / 2, obj[1]
        self.push_z = PUSH_HEIGHT * height + 0.004  # TCP height: the fingertips reach 4 mm below it
        self.nominal_push = push_to_tip(
            depth, PUSH_HEIGHT * height, np.arctan2(depth, height) + TIP_MARGIN
        )
        self.target = obs["tcp_pos"][0].copy()
        self.force = 0.0  # filtered resistance: the object pushes the hand back (-x)
        self.peak = 0.0
        self.quiet = 0.0  # s the resistance has stayed low after its peak

    def policy(self, obs, wrench):
        s = self.style.speed
        self.force += (-wrench[0, 0] - self.force) * (DT / FORCE_TAU)
        behind = self.back_x - FINGER_HALF - 0.03
        if self.phase in ("start", "pause"):
            self.approach(np.array([behind, self.y, self.push_z + 0.06]))
        elif self.phase == "descend":
            self.target, arrived = move_toward(
                self.target, np.array([behind, self.y, self.push_z]), 0.05 * s
            )
            if arrived:
                self.goto("approach")
        elif self.phase == "approach":
            touch_x = self.back_x - FINGER_HALF
            self.target, arrived = move_toward(
                self.target, np.array([touch_x, self.y, self.push_z]), 0.03 * s
            )
            self.felt = self.force > CONTACT_N
            if self.felt or arrived:
                self.contact_x = obs["tcp_pos"][0, 0] if self.felt else touch_x
                self.goto("push")
        elif self.phase == "push":
            self._push(wrench, s)
        elif (
            self.phase == "nudge"
        ):  # balancing or leaning on the ledge: on until it has left the fingertips
            self.target[0] += NUDGE_SPEED * s * DT
            if self.force > ZERO_N:
                self.last_touch_x = self.target[0]
            if (
                self.target[0] - self.last_touch_x >= NUDGE
                or self.target[0] >= self.contact_x + MAX_PUSH
            ):
                self._retract()
        elif self.phase == "retract":
            self.target, arrived = move_toward(self.target, self.retract, 0.06 * s)
            if arrived:
                self.goto("done")
        return Command.single(self.target, DOWN, 0.0)

    def _push(self, wrench: np.ndarray, s: float) -> None:
        self.peak = max(self.peak, self.force)
        self.felt |= self.force > CONTACT_N
        low = self.force < max(TIPPED * self.peak, ZERO_N)
        self.quiet = self.quiet + DT if self.felt and low else 0.0
        speed = EASE_SPEED if self.felt and self.force < EASE * self.peak else PUSH_SPEED
        limit = self.contact_x + (MAX_PUSH if self.felt else self.nominal_push)
        self.target[0] = min(self.target[0] + speed * s * DT, limit)
        rise = RIDE_GAIN * wrench[0, 2] if wrench[0, 2] > RIDE_N else -SINK_SPEED
        self.target[2] = clip(self.target[2] + rise * DT, self.push_z, self.push_z + MAX_RIDE)
        if self.quiet >= TIPPED_S:
            self.last_touch_x = self.target[0]
            self.goto("nudge")
        elif self.target[0] >= limit:
            self._retract()

    def _retract(self) -> None:
        self.retract = self.target + np.array([-0.04, 0.0, 0.06])
        self.goto("retract")
