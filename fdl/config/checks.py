"""The valid values of every config key, checked when a config is composed (before
anything is written).

A schema field declares its rule with `value(default, rule)` (fdl/config/schema.py); a section
dataclass with a `from_mapping` constructor (schedule, student) validates itself; `RELATIONS` are
the rules that tie two keys together. A violation is one line naming the key, the value and what is
valid, e.g. "data.val_fraction=1.5 is invalid: must be in (0, 1)".
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from omegaconf import DictConfig, OmegaConf

RULE = "rule"  # the dataclass field metadata key holding a field's rule


@dataclass(frozen=True)
class Range:
    """A finite number (each element of a list, which must not be empty) within the bounds;
    None is unbounded."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def __str__(self) -> str:
        if self.low is not None and self.high is not None:
            return (
                f"in {'(' if self.low_open else '['}{self.low:g}, "
                f"{self.high:g}{')' if self.high_open else ']'}"
            )
        if self.low is not None:
            return f"{'>' if self.low_open else '>='} {self.low:g}"
        return (
            f"{'<' if self.high_open else '<='} {self.high:g}"
            if self.high is not None
            else "finite"
        )

    def problem(self, value) -> str | None:
        items = (
            list(value) if isinstance(value, Sequence) and not isinstance(value, str) else [value]
        )
        if not items:
            return "must not be empty"
        for x in items:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                return f"must be a finite number {self}"
            too_low = self.low is not None and (x <= self.low if self.low_open else x < self.low)
            too_high = self.high is not None and (
                x >= self.high if self.high_open else x > self.high
            )
            if too_low or too_high:
                return f"must be {self}" if len(items) == 1 else f"every element must be {self}"
        return None


@dataclass(frozen=True)
class OneOf:
    choices: tuple

    def problem(self, value) -> str | None:
        return None if value in self.choices else f"must be one of {list(self.choices)}"


@dataclass(frozen=True)
class Name:
    """A non-empty name usable as a path component (names run directories); with
    `unique_list`, a list of them."""

    unique_list: bool = False
    PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")

    def problem(self, value) -> str | None:
        items = list(value) if self.unique_list else [value]
        if self.unique_list and (not items or len(set(items)) != len(items)):
            return "must be a non-empty list of distinct names"
        if not all(isinstance(x, str) and self.PATTERN.match(x) for x in items):
            return (
                "must be a name of letters, digits, '_', '-' or '.' (not starting with '.', "
                "'_' or '-')"
            )
        return None


@dataclass(frozen=True)
class Text:
    """Any non-empty string (a path, a storage location)."""

    def problem(self, value) -> str | None:
        return None if isinstance(value, str) and value.strip() else "must be a non-empty string"


@dataclass(frozen=True)
class OrNone:
    """None (the documented fallback) or a value satisfying `rule`."""

    rule: object

    def problem(self, value) -> str | None:
        if value is None:
            return None
        problem = self.rule.problem(value)
        return None if problem is None else f"{problem} (or null)"


POSITIVE = Range(0, low_open=True)
NON_NEGATIVE = Range(0)
AT_LEAST_ONE = Range(1)
SEED = Range(0, 2**32 - 1)  # what L.seed_everything and numpy seeding accept
OPEN_UNIT = Range(0, 1, low_open=True, high_open=True)
DROPOUT = Range(0, 1, high_open=True)
ANY = None  # marks a key without a constraint beyond its type (bools)


def value(default, rule):
    """A schema field with its default and its rule (lists get a fresh copy per instance)."""
    metadata = {RULE: rule}
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: list(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def _is_section(tp) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def field_problems(cls, cfg: DictConfig, prefix: str = "") -> list[str]:
    """Violations of the field rules of dataclass `cls` (recursively) by the section `cfg`."""
    problems = []
    types = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key, node, section = f"{prefix}{f.name}", cfg[f.name], types[f.name]
        if _is_section(section):
            if hasattr(section, "from_mapping"):
                try:
                    section.from_mapping(OmegaConf.to_container(node, resolve=True))
                except (TypeError, ValueError) as err:
                    problems.append(str(err))
            else:
                problems += field_problems(section, node, f"{key}.")
            continue
        rule = f.metadata.get(RULE, ANY)
        plain = OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node
        if rule is not None and (problem := rule.problem(plain)):
            problems.append(f"{key}={plain!r} is invalid: {problem}")
    return problems


def _square(n) -> bool:
    return n >= 1 and math.isqrt(n) ** 2 == n


def _divides(rate, base) -> bool:
    ratio = base / rate
    return abs(ratio - round(ratio)) < 1e-9


# (keys, holds(cfg), what must hold): rules tying keys together, checked once every key is in range.
RELATIONS: list[tuple[tuple[str, ...], Callable[[DictConfig], bool], str]] = [
    (
        ("model.d_model", "model.n_heads"),
        lambda c: c.model.d_model % c.model.n_heads == 0,
        "model.d_model must be divisible by model.n_heads",
    ),
    (
        ("model.d_model",),
        lambda c: c.model.d_model % 2 == 0,
        "model.d_model must be even (sinusoidal flow-time embedding)",
    ),
    (
        ("model.vision_tokens",),
        lambda c: _square(c.model.vision_tokens),
        "model.vision_tokens must be a square number",
    ),
    (
        ("model.force_signal", "model.force_encoder"),
        lambda c: c.model.force_signal == "wrench" or c.model.force_encoder != "none",
        "model.force_signal=joint_torque needs a force encoder (model.force_encoder=tcn "
        "or instant)",
    ),
    (
        ("model.torque_head", "model.force_signal"),
        lambda c: not c.model.torque_head or c.model.force_signal == "joint_torque",
        "model.torque_head=true predicts joint torques: set model.force_signal=joint_torque",
    ),
    (
        ("deploy.student_hz", "data.control_hz"),
        lambda c: _divides(c.deploy.student_hz, c.data.control_hz),
        "deploy.student_hz must divide data.control_hz",
    ),
    (
        ("deploy.student_backend", "deploy.student_onnx"),
        lambda c: c.deploy.student_backend != "onnx" or c.deploy.student_onnx is not None,
        "deploy.student_backend=onnx needs deploy.student_onnx=PATH, the file `fdl export student "
        "RUN --onnx PATH` writes",
    ),
    (
        ("deploy.student_backend", "deploy.student_onnx"),
        lambda c: c.deploy.student_backend == "onnx" or c.deploy.student_onnx is None,
        "deploy.student_onnx is read only with deploy.student_backend=onnx: set that too, or drop "
        "deploy.student_onnx",
    ),
    (
        ("realtime.tick_phase_ms", "realtime.command_deadline_ms", "data.control_hz"),
        lambda c: (
            c.realtime.tick_phase_ms < c.realtime.command_deadline_ms <= 1000.0 / c.data.control_hz
        ),
        "realtime.tick_phase_ms < realtime.command_deadline_ms <= the control period (1000 / "
        "data.control_hz ms) must hold",
    ),
    (
        ("realtime.teacher_timeout_s", "realtime.reference_delay_s"),
        lambda c: c.realtime.teacher_timeout_s > c.realtime.reference_delay_s,
        "realtime.teacher_timeout_s must exceed the emulated reference delay "
        "realtime.reference_delay_s",
    ),
]


def problems(schema, cfg: DictConfig) -> list[str]:
    """Every violation of the rules by the composed `cfg` of dataclass `schema`."""
    found = field_problems(schema, cfg)
    if found:
        return found
    return [
        f"{rule} (got {', '.join(f'{k}={OmegaConf.select(cfg, k)!r}' for k in keys)})"
        for keys, holds, rule in RELATIONS
        if not holds(cfg)
    ]
