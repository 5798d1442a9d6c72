"""The executor of asynchronous deployment (docs/architecture.md sec. 4 "Executor", paper
Sec. III-E), simulator-free.

    ex = Executor(ExecutorConfig(use_delay_correction=False, ...), normalizer, n_arms=A)
    ex.submit_reference(Reference(chunk, pos_k, rot_k, t_k, context), ready_time=r_k)
        -> reference id
    q = ex.start_student_query(t)          -> StudentQuery | None (None while no reference is ready)
        q.inputs: {"context": Prefix (1, N, d_E), "reference": (1, K, 9A), "timing": (1, 2)}
            for the student;
        the loop adds the normalized state S_t (1, 10A) and the wrench history (1, T, 6A) + mask
    ex.complete_student_query(q.id, (dF_hat, dD_hat) each (K, 9A) or (1, K, 9A), ready_time) -> bool
    ex.command(t) -> Command(pos (A, 3), rot (A, 3, 3), gripper (A,), source, reference_id,
                             query_id, step, composition, cache_age_s, beyond_range) | None
                     (composition: the clipped correction parts it executed; cache_age_s: the
                      age t_s - t_k its student query was given; beyond_range: older than the
                      student's trained ages)
    commands([ex, ...], [t, ...])          -> each executor's command(t), the poses of a lockstep
                                              batch converted in one call (bit for bit each
                                              one's own)

Its rules (references, student queries, validity, the command, clipping, stale references, flags):
docs/evaluation.md, "The executor".
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace

import torch
from scipy.spatial.transform import Rotation

from fdl.config.schema import STALE_REFERENCE_RULES, DataConfig, DeployConfig, StudentConfig
from fdl.config.sections import section_dataclass
from fdl.conventions.layout import PER_ARM, POSE_PER_ARM, pose_indices, to_absolute
from fdl.conventions.normalizer import Normalizer
from fdl.conventions.rotations import matrix_to_6d, rotation_angle, six_d_to_matrix
from fdl.conventions.timing import (
    TIME_EPS,
    chunk_step,
    interpolate_chunk_at,
    interpolate_chunk_times,
    timing_features_at,
)
from fdl.deploy.reference import CachedReference, Reference, ReferenceCache

PREDICTIONS = ("corrections", "combined", "full_action")
CLIP_KEYS = (
    "clip_translation_mm",
    "clip_rotation_deg",
    "clip_total_translation_mm",
    "clip_total_rotation_deg",
)


@dataclass(frozen=True)
class ExecutorConfig:
    """How deployment composes commands; validated at construction (see the module doc).

    The flags come from the methods table (fdl.methods), the bounds from the `deploy` section, f_A
    from `data` and K from `student`, with the schema's defaults (from_run_config reads them
    from a run config)."""

    use_force_correction: bool = True
    use_delay_correction: bool = True
    direct_chunks: bool = False  # baselines: execute the submitted chunks directly, no student
    # corrections | combined (dF_hat is the total) | full_action (P(cond) + Gamma)
    prediction: str = "corrections"
    # per arm, each of dF_hat and dD_hat (math.inf: off)
    clip_translation_mm: float = DeployConfig.clip_translation_mm
    clip_rotation_deg: float = DeployConfig.clip_rotation_deg  # per arm, each of dF_hat and dD_hat
    # per arm, the composed correction
    clip_total_translation_mm: float = DeployConfig.clip_total_translation_mm
    # per arm, the composed correction
    clip_total_rotation_deg: float = DeployConfig.clip_total_rotation_deg
    # STALE_REFERENCE_RULES, for queries beyond the trained ages
    stale_reference: str = DeployConfig.stale_reference
    # the delay correction's age limit and the fade before it (math.inf: no limit)
    delay_max_age_s: float = DeployConfig.delay_correction_max_age_s
    delay_fade_s: float = DeployConfig.delay_correction_fade_s
    # the student's largest trained cache age (its checkpoint; inf: unknown)
    trained_max_age_s: float = math.inf
    image_hz: float = DataConfig.image_hz  # f_A, the chunk step rate
    k_steps: int = StudentConfig.K  # K, correction steps per student result

    def __post_init__(self):
        for name in ("use_force_correction", "use_delay_correction", "direct_chunks"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"executor.{name} must be a bool, got {getattr(self, name)!r}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"executor.prediction={self.prediction!r} is not one of {PREDICTIONS}")
        for name in CLIP_KEYS:
            value = float(getattr(self, name))
            if math.isnan(value) or value <= 0:
                raise ValueError(
                    f"executor.{name} must be > 0 (math.inf disables clipping), got {value}"
                )
        if self.stale_reference not in STALE_REFERENCE_RULES:
            raise ValueError(
                f"executor.stale_reference={self.stale_reference!r} is not one of "
                f"{STALE_REFERENCE_RULES}"
            )
        if math.isnan(self.delay_max_age_s) or self.delay_max_age_s <= 0:
            raise ValueError(
                "executor.delay_max_age_s must be > 0 (math.inf: no limit), got "
                f"{self.delay_max_age_s}"
            )
        if not (math.isfinite(self.delay_fade_s) and self.delay_fade_s >= 0):
            raise ValueError(
                f"executor.delay_fade_s must be finite and >= 0, got {self.delay_fade_s}"
            )
        if math.isnan(self.trained_max_age_s) or self.trained_max_age_s <= 0:
            raise ValueError(
                "executor.trained_max_age_s must be > 0 (math.inf: no bound), got "
                f"{self.trained_max_age_s}"
            )
        if not (math.isfinite(self.image_hz) and self.image_hz > 0):
            raise ValueError(f"executor.image_hz must be finite and > 0, got {self.image_hz}")
        if int(self.k_steps) < 1:
            raise ValueError(f"executor.k_steps must be >= 1, got {self.k_steps}")
        if self.direct_chunks and (self.use_force_correction or self.use_delay_correction):
            raise ValueError(
                "executor.direct_chunks executes the teacher's chunks without a student: set "
                "use_force_correction=false and use_delay_correction=false"
            )
        if self.prediction != "corrections" and not (
            self.use_force_correction and self.use_delay_correction
        ):
            raise ValueError(
                f"executor.prediction={self.prediction} executes one predicted total correction; "
                "it has no separate corrections to switch off"
            )

    @property
    def uses_student(self) -> bool:
        """Whether student results are executed (False for direct_chunks and with both
        corrections off)."""
        return not self.direct_chunks and (self.use_force_correction or self.use_delay_correction)

    def delay_weight(self, cache_age_s: float) -> float:
        """The factor on the delay correction of a query of this age: 1 up to
        delay_max_age_s - delay_fade_s, falling linearly to 0 at delay_max_age_s, 0 beyond (a zero
        fade: 1 up to the limit, TIME_EPS tolerance, 0 beyond)."""
        over = float(cache_age_s) - self.delay_max_age_s
        if over > TIME_EPS:
            return 0.0
        if self.delay_fade_s == 0 or over <= -self.delay_fade_s:
            return 1.0
        return max(0.0, -over / self.delay_fade_s)

    @classmethod
    def from_run_config(cls, cfg, **flags) -> ExecutorConfig:
        """The bounds, stale rule, delay age limit, f_A and K of a run config (deploy.clip_*,
        deploy.stale_reference, deploy.delay_correction_*, data.image_hz, student.K) with these
        flags; trained_max_age_s comes from the student (fdl.deploy.policy)."""
        return cls(
            **flags,
            **{k: float(cfg.deploy[k]) for k in CLIP_KEYS},
            image_hz=float(cfg.data.image_hz),
            k_steps=int(cfg.student.K),
            stale_reference=str(cfg.deploy.stale_reference),
            delay_max_age_s=(
                math.inf
                if cfg.deploy.delay_correction_max_age_s is None
                else float(cfg.deploy.delay_correction_max_age_s)
            ),
            delay_fade_s=float(cfg.deploy.delay_correction_fade_s),
        )

    @classmethod
    def from_mapping(cls, values: Mapping) -> ExecutorConfig:
        """From a dict/DictConfig section; an unknown key is an error naming it."""
        kinds = {f.name: type(getattr(cls, f.name)) for f in fields(cls)}
        return section_dataclass(
            cls, values, "executor", lambda k, v: v if kinds[k] is bool else kinds[k](v)
        )


def step_times(start_time: float, k_steps: int, image_hz: float) -> list[float]:
    """A student query's step times t_j = t_s + (j-1)/f_A, j = 1..K."""
    return [start_time + j / image_hz for j in range(k_steps)]


@dataclass(eq=False)
class StudentQuery:
    """One student query: started at t_s, paired with `reference` for good, result for
    t_j = t_s + (j-1)/f_A."""

    id: int
    start_time: float  # t_s = t_1
    reference: CachedReference  # the reference latest (completed) at t_s
    k_steps: int
    image_hz: float
    inputs: dict  # student inputs built from the paired reference (see the module doc)
    reference_steps: torch.Tensor  # (K, 10A) float64: the paired reference interpolated at t_1..t_K
    # its cache age exceeds the student's trained ages (see Stale references)
    beyond_range: bool = False
    # the factor on its delay correction, ExecutorConfig.delay_weight of its cache age
    delay_weight: float = 1.0
    result: tuple[torch.Tensor, torch.Tensor] | None = None  # (dF_hat, dD_hat) (K, 9A) float64
    ready_time: float | None = None

    @property
    def cache_age_s(self) -> float:
        """t_s - t_k, the true age of its reference when it started (before any clamp)."""
        return self.start_time - self.reference.query_time

    @property
    def step_times(self) -> list[float]:
        """(K,) t_j = t_s + (j-1)/f_A (the figures of numpy's t_s + arange(K) / f_A)."""
        return step_times(self.start_time, self.k_steps, self.image_hz)

    @property
    def expiry_time(self) -> float:
        """t_K + 1/f_A: from here on every step has expired."""
        return self.start_time + self.k_steps / self.image_hz

    def step_at(self, t: float) -> int | None:
        """Active step j (1-based) at t: the latest t_j <= t (TIME_EPS tolerance),
        or None if expired."""
        j0 = chunk_step(t, self.start_time, self.image_hz)
        return j0 + 1 if j0 < self.k_steps else None

    def valid_at(self, t: float) -> bool:
        """Complete (ready <= t) and not expired."""
        return (
            self.ready_time is not None
            and self.ready_time <= t + TIME_EPS
            and self.step_at(t) is not None
        )


@dataclass(frozen=True)
class Composition:
    """The corrections of one student step, normalized pose channels (9A,), clipped as executed."""

    reference: torch.Tensor  # P(A_ref(t_j))
    # the clipped dF_hat part (0 when switched off; None: no separate parts)
    force: torch.Tensor | None
    delay: torch.Tensor | None  # the clipped dD_hat part times its age weight (likewise)
    total: torch.Tensor  # the clipped total: P(A_cmd) = reference + total


@dataclass(frozen=True, eq=False)
class Command:
    """An absolute command (arm base frame) and where it came from."""

    pos: torch.Tensor  # (A, 3) float64
    rot: torch.Tensor  # (A, 3, 3) float64, orthonormal (Gram-Schmidt)
    gripper: torch.Tensor  # (A,) float64
    # "student" (a student result's step) | "reference" (the reference
    # alone) | "held" (stale rule hold)
    source: str
    reference_id: int  # the reference whose S_k converted the command
    reference_time: float  # where the reference was evaluated: t_j (student) or t (reference alone)
    query_id: int | None = None  # student query (source "student")
    step: int | None = None  # its active step j, 1-based (source "student")
    # the clipped correction parts executed (source "student")
    composition: Composition | None = None
    # the age t_s - t_k of the active student query (None: no active result)
    cache_age_s: float | None = None
    # the active student query is beyond the trained ages (see Stale references)
    beyond_range: bool = False


# Most corrections lie well within both bounds, and then clipping returns them as they are (through
# the same tensor operations). CorrectionClip first decides that on Python floats, bound by bound
# (_moves_within, _turns_within), and computes on tensors only a bound that may act: the translation
# norm and the turn angle agree with the tensor figures of `magnitude` to ~1e-13
# (tests/test_executor.py), so a figure below its bound by the relative margin below means the
# tensor figure is below it too; anything closer to a bound takes the tensor path, which decides as
# it always did. The outcome is bit for bit the tensor path's in every case.
_SCREEN_MARGIN = 1e-9


def _moves_within(c: list[float], translation_mm: float) -> bool:
    """Whether a correction (9 raw floats of one arm) clearly stays within the translation bound."""
    return math.hypot(c[0], c[1], c[2]) * 1000.0 < translation_mm * (1.0 - _SCREEN_MARGIN)


def _turns_within(c: list[float], r: list[float], rotation_deg: float) -> bool:
    """Whether a correction (9 raw floats of one arm) on raw reference pose r clearly stays within
    the rotation bound."""
    if math.isinf(rotation_deg):
        return True
    limit = rotation_deg * (1.0 - _SCREEN_MARGIN)
    return _turn_deg_bound(r[3:], c[3:]) < limit or _turn_deg(r[3:], c[3:]) < limit


def _turn_deg_bound(r6: list[float], c6: list[float]) -> float:
    """An upper bound (deg) on the turn between the Gram-Schmidt rotations of r6 and r6 + c6,
    from first principles:
    |b1' - b1| <= e1 = 2|d1|/|a1|, |b2' - b2| <= e2 = 2 (2|d2| + 2|a2| e1) / |a2 - (b1.a2) b1|,
    |b3' - b3| <= e1 + e2, and |R' - R|_F = 2 sqrt(2) sin(angle / 2); inf where it says nothing."""
    a1, a2, d1, d2 = r6[:3], r6[3:], c6[:3], c6[3:]
    n1, n2 = math.hypot(*a1), math.hypot(*a2)
    if n1 < 1e-6:
        return math.inf
    along = (a1[0] * a2[0] + a1[1] * a2[1] + a1[2] * a2[2]) / n1
    across = math.sqrt(max(n2 * n2 - along * along, 0.0))
    if across < 1e-6:
        return math.inf
    e1 = 2.0 * math.hypot(*d1) / n1
    e2 = 2.0 * (2.0 * math.hypot(*d2) + 2.0 * n2 * e1) / across
    half = math.sqrt(e1 * e1 + e2 * e2 + (e1 + e2) ** 2) / (2.0 * math.sqrt(2.0))
    return math.inf if half >= 1.0 else math.degrees(2.0 * math.asin(half))


def _turn_deg(r6: list[float], c6: list[float]) -> float:
    """The geodesic angle (deg) between the Gram-Schmidt rotations of the 6D columns r6 and r6 + c6,
    in Python floats (the figure `magnitude` computes on tensors); inf where a
    column is near zero."""
    rot_a, rot_b = _gram_schmidt(r6), _gram_schmidt([x + y for x, y in zip(r6, c6, strict=True)])
    if rot_a is None or rot_b is None:
        return math.inf
    rel = [
        [sum(rot_a[i][k] * rot_b[j][k] for k in range(3)) for j in range(3)] for i in range(3)
    ]  # Ra^T Rb
    sin = math.sqrt(sum((rel[i][j] - rel[j][i]) ** 2 for i in range(3) for j in range(3))) / (
        2.0 * math.sqrt(2.0)
    )
    cos = (rel[0][0] + rel[1][1] + rel[2][2] - 1.0) / 2.0
    return math.degrees(math.atan2(sin, cos))


def _gram_schmidt(six: list[float]) -> list[list[float]] | None:
    """The columns [b1, b2, b3] of six_d_to_matrix for one 6-vector of floats, None if a
    column is near zero."""
    a1, a2 = six[:3], six[3:]
    n1 = math.hypot(*a1)
    if n1 < 1e-6:
        return None
    b1 = [x / n1 for x in a1]
    dot = b1[0] * a2[0] + b1[1] * a2[1] + b1[2] * a2[2]
    a2 = [y - dot * x for x, y in zip(b1, a2, strict=True)]
    n2 = math.hypot(*a2)
    if n2 < 1e-6:
        return None
    b2 = [x / n2 for x in a2]
    return [
        b1,
        b2,
        [
            b1[1] * b2[2] - b1[2] * b2[1],
            b1[2] * b2[0] - b1[0] * b2[2],
            b1[0] * b2[1] - b1[1] * b2[0],
        ],
    ]


class CorrectionClip:
    """Per-arm physical bounds on pose corrections (see Clipping in the module
    doc); float64 throughout.

    clip = CorrectionClip(pose_mean (9A,), pose_std (9A,), n_arms)  # the normalizer's pose channels
    mm (A,), deg (A,) = clip.magnitude(c (9A,), r (9A,))
        # what correction c applies to reference pose r
    c' (9A,) = clip(c, r, translation_mm, rotation_deg)    # within both bounds, arm by arm
    """

    def __init__(self, pose_mean: torch.Tensor, pose_std: torch.Tensor, n_arms: int):
        self.mean, self.std, self.n_arms = pose_mean.double(), pose_std.double(), int(n_arms)

    def _raw(self, c: torch.Tensor, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(A, 9) raw correction and raw reference pose (translation in m, 6D columns)."""
        shape = (self.n_arms, POSE_PER_ARM)
        return (c * self.std).view(shape), (r * self.std + self.mean).view(shape)

    def magnitude(self, c: torch.Tensor, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Translation (mm) and rotation (deg) that correction c applies to reference pose r,
        per arm: (A,), (A,)."""
        raw_c, raw_r = self._raw(c, r)
        angle = rotation_angle(
            six_d_to_matrix(raw_r[:, 3:]), six_d_to_matrix(raw_r[:, 3:] + raw_c[:, 3:])
        )
        return raw_c[:, :3].norm(dim=-1) * 1000.0, torch.rad2deg(angle)

    def __call__(
        self, c: torch.Tensor, r: torch.Tensor, translation_mm: float, rotation_deg: float
    ) -> torch.Tensor:
        raw_c, raw_r = self._raw(c, r)
        arms = list(zip(raw_c.tolist(), raw_r.tolist(), strict=True))
        moves = all(_moves_within(arm_c, translation_mm) for arm_c, _ in arms)
        turns = all(_turns_within(arm_c, arm_r, rotation_deg) for arm_c, arm_r in arms)
        if moves and turns:
            return raw_c.flatten() / self.std  # what the lines below give when no bound acts
        out = raw_c.clone()
        if (
            not moves
        ):  # within the bound the factor is exactly 1.0: the multiplication changes no bit
            mm = raw_c[:, :3].norm(dim=-1) * 1000.0  # magnitude's translation
            out[:, :3] *= (translation_mm / mm.clamp_min(1e-12)).clamp_max(1.0)[:, None]
        if turns:  # every arm's angle is clearly below the bound: no arm would turn back
            return out.flatten() / self.std
        self.turn_back(out, raw_c, raw_r, self.magnitude(c, r)[1], rotation_deg)
        return out.flatten() / self.std

    @staticmethod
    def turn_back(
        out: torch.Tensor,
        raw_c: torch.Tensor,
        raw_r: torch.Tensor,
        deg: torch.Tensor,
        rotation_deg: float,
    ) -> None:
        """Replace the rotation columns of `out` (A, 9) for each arm whose turn deg (A,) exceeds the
        bound by the rotation on the geodesic from R(raw_r) to R(raw_r + raw_c) at exactly the
        bound (minus raw_r)."""
        for arm in torch.nonzero(deg > rotation_deg).flatten().tolist():
            r0 = six_d_to_matrix(raw_r[arm, 3:])
            turn = Rotation.from_matrix(
                (r0.T @ six_d_to_matrix(raw_r[arm, 3:] + raw_c[arm, 3:])).numpy()
            )
            step = Rotation.from_rotvec(
                turn.as_rotvec() * (rotation_deg / float(deg[arm]))
            ).as_matrix()
            out[arm, 3:] = matrix_to_6d(r0 @ torch.from_numpy(step)) - raw_r[arm, 3:]


class Executor:
    """The deployment executor: reference cache, student queries and commands on
    an explicit clock."""

    def __init__(
        self, config: ExecutorConfig | Mapping | None, normalizer: Normalizer, n_arms: int
    ):
        self.config = (
            config
            if isinstance(config, ExecutorConfig)
            else ExecutorConfig.from_mapping(config or {})
        )
        self.n_arms = int(n_arms)
        if not bool(normalizer.fitted):
            raise RuntimeError(
                "the executor needs a fitted normalizer (the one stored with the teacher/student)"
            )
        if normalizer.action_mean.numel() != PER_ARM * self.n_arms:
            raise ValueError(
                f"the normalizer has {normalizer.action_mean.numel()} action channels, "
                f"{self.n_arms} arm(s) need {PER_ARM * self.n_arms}"
            )
        self._mean = normalizer.action_mean.detach().to("cpu", torch.float64).clone()
        self._std = normalizer.action_std.detach().to("cpu", torch.float64).clone()
        self.pose_index = torch.tensor(pose_indices(self.n_arms))
        self.pose_dim = POSE_PER_ARM * self.n_arms
        self.clip = CorrectionClip(
            self._mean[self.pose_index], self._std[self.pose_index], self.n_arms
        )
        self.references = ReferenceCache(self.n_arms)
        self.reset()

    def reset(self) -> None:
        """Forget references, queries and the clock (a new episode)."""
        self.references.reset()
        self._queries: dict[
            int, StudentQuery
        ] = {}  # live queries by id (ids follow the start order)
        self._next_query = 0
        # (query id, step, command) of the held step
        self._memo: tuple[int, int, Command] | None = None
        self._last: Command | None = None  # the last command returned (stale rule hold)

    @property
    def now(self) -> float:
        return self.references.now

    @property
    def uses_student(self) -> bool:
        return self.config.uses_student

    # --- references -------------------------------------------------------------------------------
    def submit_reference(self, reference: Reference, ready_time: float) -> int:
        """Cache a reference query (started at reference.query_time) usable from ready_time
        on; returns its id."""
        if self.uses_student and reference.context is None:
            raise ValueError(
                "this executor runs a student: a reference needs its pooled prefix as context"
            )
        if reference.chunk.shape[-1:] != (PER_ARM * self.n_arms,):
            raise ValueError(
                f"Reference.chunk must be (H, {PER_ARM * self.n_arms}), got "
                f"{tuple(reference.chunk.shape)}"
            )
        return self.references.submit(reference, ready_time)

    def latest_reference(self, t: float) -> CachedReference | None:
        """The reference latest (completed) at t, or None; advances the clock."""
        return self.references.latest(t)

    # --- student queries --------------------------------------------------------------------------
    def start_student_query(self, t_start: float) -> StudentQuery | None:
        """Start a student query at t_start, paired with the reference latest at t_start (None
        if there is none)."""
        if not self.uses_student:
            raise RuntimeError(
                f"this executor runs no student (direct_chunks={self.config.direct_chunks}, "
                f"use_force_correction={self.config.use_force_correction}, "
                f"use_delay_correction={self.config.use_delay_correction})"
            )
        t_start = float(t_start)
        ref = self.references.latest(t_start)
        if ref is None:
            return None
        cfg = self.config
        times = step_times(t_start, cfg.k_steps, cfg.image_hz)
        # (K, 10A) float64
        interp = interpolate_chunk_times(ref.chunk, ref.query_time, times, cfg.image_hz)
        age, phase = timing_features_at(t_start, ref.query_time, cfg.image_hz)
        beyond = age > cfg.trained_max_age_s + TIME_EPS
        if beyond and cfg.stale_reference == "clamp":
            age = cfg.trained_max_age_s
        inputs = {
            "context": ref.context,
            "reference": interp.index_select(-1, self.pose_index).float()[None],
            "timing": torch.tensor([[age, phase]], dtype=torch.float32),
        }  # rounded as .float() rounds
        query = StudentQuery(
            self._next_query,
            t_start,
            ref,
            cfg.k_steps,
            cfg.image_hz,
            inputs,
            interp,
            beyond,
            delay_weight=cfg.delay_weight(t_start - ref.query_time),
        )
        self._queries[query.id] = query
        self._next_query += 1
        return query

    def complete_student_query(self, query_id: int, result, ready_time: float) -> bool:
        """Store the student's (dF_hat, dD_hat), usable from ready_time on.

        Each of shape (K, 9A) or (1, K, 9A). Returns False (and stores nothing) when the query was
        already dropped because its steps expired or a newer result superseded it; an id never
        issued is a KeyError.
        """
        query_id = int(query_id)
        if query_id < 0 or query_id >= self._next_query:
            raise KeyError(f"no student query {query_id} was started")
        query = self._queries.get(query_id)
        if query is None:
            return False
        if query.result is not None:
            raise ValueError(f"student query {query_id} was already completed")
        ready_time = float(ready_time)
        if not math.isfinite(ready_time) or ready_time < query.start_time - TIME_EPS:
            raise ValueError(
                f"ready_time {ready_time} must be finite and >= the query's start "
                f"{query.start_time}"
            )
        if ready_time < self.now - TIME_EPS:
            raise ValueError(f"ready_time {ready_time} lies before the current time {self.now}")
        d_force, d_delay = result
        shape = (self.config.k_steps, self.pose_dim)
        out = []
        for name, x in (("dF_hat", d_force), ("dD_hat", d_delay)):
            x = torch.as_tensor(x).detach().to("cpu", torch.float64)
            if x.ndim == 3 and x.shape[0] == 1:
                x = x[0]
            if tuple(x.shape) != shape:
                raise ValueError(
                    f"student result {name} must be {shape} (or batch 1 of it), got "
                    f"{tuple(x.shape)}"
                )
            if not bool(torch.isfinite(x).all()):
                raise ValueError(f"student result {name} of query {query_id} contains NaN or inf")
            out.append(x.clone())
        query.result, query.ready_time = (out[0], out[1]), max(ready_time, query.start_time)
        return True

    def queries(self) -> list[StudentQuery]:
        """The live student queries, oldest first."""
        return list(self._queries.values())

    # --- commands ---------------------------------------------------------------------------------
    def _active(self, t: float) -> tuple[StudentQuery, int] | None:
        """The most recently started valid result at t and its active step; drops queries
        never usable again."""
        for qid in sorted(self._queries, reverse=True):
            query = self._queries[qid]
            if query.valid_at(t):
                # older queries have earlier steps: they expire no later than this
                # one, so never win again
                self._queries = {i: q for i, q in self._queries.items() if i >= qid}
                return query, query.step_at(t)
        self._queries = {
            i: q for i, q in self._queries.items() if q.step_at(t) is not None
        }  # drop expired ones
        return None

    def _raw_action(self, vec: torch.Tensor) -> torch.Tensor:
        """A normalized relative action (10A,) de-normalized."""
        return vec * self._std + self._mean

    def _absolute(self, ref: CachedReference, vec: torch.Tensor):
        return to_absolute(ref.state_pos, ref.state_rot, self._raw_action(vec), self.n_arms)

    def _composition(self, query: StudentQuery, j: int, reference: torch.Tensor) -> Composition:
        """The clipped corrections of step j (1-based) of a completed query on its reference pose
        (9A,) at t_j (see Clipping in the module doc)."""
        cfg, clip = self.config, self.clip
        d_force, d_delay = query.result[0][j - 1], query.result[1][j - 1]
        force = delay = None
        if cfg.prediction == "full_action":
            total = d_force + d_delay - reference
        elif cfg.prediction == "combined":
            total = d_force + d_delay
        else:
            force, delay = (
                clip(x, reference, cfg.clip_translation_mm, cfg.clip_rotation_deg)
                if on
                else torch.zeros_like(x)
                for x, on in (
                    (d_force, cfg.use_force_correction),
                    (d_delay, cfg.use_delay_correction),
                )
            )
            if query.delay_weight < 1.0:
                delay = delay * query.delay_weight
            total = force + delay
        total = clip(total, reference, cfg.clip_total_translation_mm, cfg.clip_total_rotation_deg)
        return Composition(reference, force, delay, total)

    def _compose(self, query: StudentQuery, j: int) -> _Composed:
        """Step j of a completed query up to its absolute pose: the clipped corrections
        and the raw vector."""
        vec = query.reference_steps[
            j - 1
        ].clone()  # interpolate_chunk_at(ref.chunk, ref.query_time, t_j) to the bit
        composed = self._composition(query, j, vec[self.pose_index])
        vec[self.pose_index] = composed.reference + composed.total
        return _Composed(self, query, j, composed, self._raw_action(vec))

    def _finish(
        self, step: _Composed, pos: torch.Tensor, rot: torch.Tensor, gripper: torch.Tensor
    ) -> Command:
        """The command of a composed step from its absolute pose (A, 3), (A, 3, 3) and gripper (A,);
        held until the active step changes."""
        query, j = step.query, step.step
        t_j = query.step_times[j - 1]
        cmd = Command(
            pos,
            rot,
            gripper,
            "student",
            query.reference.id,
            t_j,
            query.id,
            j,
            step.composition,
            query.cache_age_s,
            query.beyond_range,
        )
        self._memo, self._last = (query.id, j, cmd), cmd
        return cmd

    def _reference_alone(
        self, ref: CachedReference, t: float, query: StudentQuery | None = None
    ) -> Command:
        """The reference interpolated at t (held past its end), re-expressed with its S_k;
        tagged with `query`."""
        vec = interpolate_chunk_at(ref.chunk, ref.query_time, t, self.config.image_hz)
        pos, rot, gripper = self._absolute(ref, vec)
        if query is None:
            return Command(pos, rot, gripper, "reference", ref.id, t)
        return Command(
            pos,
            rot,
            gripper,
            "reference",
            ref.id,
            t,
            cache_age_s=query.cache_age_s,
            beyond_range=query.beyond_range,
        )

    def _stale(self, t: float, query: StudentQuery, ref: CachedReference) -> Command:
        """The command replacing a beyond-range result under
        stale_reference = reference_alone | hold."""
        if self.config.stale_reference == "hold" and self._last is not None:
            return replace(
                self._last, source="held", cache_age_s=query.cache_age_s, beyond_range=True
            )
        return self._reference_alone(ref, t, query)

    def command(self, t: float) -> Command | None:
        """The absolute command at t (see the module doc), or None when no
        reference is ready yet."""
        return commands([self], [t])[0]

    def _begin(self, t: float) -> Command | _Composed | None:
        """command(t), or the newly composed student step it executes, whose absolute pose
        `commands` converts."""
        t = float(t)
        ref = self.references.latest(t)  # advances the clock (and checks it)
        active = self._active(t) if self.uses_student else None
        if active is None:
            cmd = None if ref is None else self._reference_alone(ref, t)
        elif active[0].beyond_range and self.config.stale_reference in ("reference_alone", "hold"):
            cmd = self._stale(t, active[0], ref)
        elif self._memo is None or self._memo[:2] != (active[0].id, active[1]):
            return self._compose(*active)
        else:
            cmd = self._memo[2]
        self._last = cmd if cmd is not None else self._last
        return cmd


@dataclass(frozen=True, eq=False)
class _Composed:
    """A student step composed up to its absolute pose: `raw` (10A,) the
    de-normalized relative action."""

    executor: Executor
    query: StudentQuery
    step: int
    composition: Composition
    raw: torch.Tensor


def commands(executors: list[Executor], times: list[float]) -> list[Command | None]:
    """Executor.command(t) of each executor at its time, the newly composed student steps of them
    all converted to absolute poses in one call (to_absolute on a stack of rows: each row's figures
    are those of its own call).

    The executors control arms of the same count (replicas of one policy's executor)."""
    if len({ex.n_arms for ex in executors}) > 1:
        raise ValueError(
            f"commands() converts the poses of executors of one arm count, got "
            f"{sorted({ex.n_arms for ex in executors})}: call it once per arm count"
        )
    out = [ex._begin(t) for ex, t in zip(executors, times, strict=True)]
    due = [(i, step) for i, step in enumerate(out) if isinstance(step, _Composed)]
    if due:
        steps = [step for _, step in due]
        refs = [step.query.reference for step in steps]
        pos, rot, gripper = to_absolute(
            torch.stack([r.state_pos for r in refs]),
            torch.stack([r.state_rot for r in refs]),
            torch.stack([step.raw for step in steps]),
            steps[0].executor.n_arms,
        )
        for k, (i, step) in enumerate(due):
            out[i] = step.executor._finish(step, pos[k], rot[k], gripper[k])
    return out
