"""The methods of docs/architecture.md sec. 6: one row each, plain data the CLI imports cheaply.

    METHODS["single_head"]    -> Method(name, kind, label, group, deploys, overlay, executor, ...)
    method("fulll")           -> KeyError naming the valid methods
    NAMES                     paper row order: baselines, Temporal Teacher, ForceDelta, ablations

Columns:
  kind            full (ForceDelta-VLA) | execution (an execution ablation of the full model's runs)
                  | retrain (its overlay changes training keys) | baseline (a teacher run directly)
  label, group    its row in the tables; group main (Table II) | execution | supervision (Table IV)
  deploys         the stage whose finished run it executes (stage1 / stage2: the teacher / agnostic
                  teacher alone; stage3: teacher and student); upstream: fdl.training.upstream
  overlay         configs/<overlay>.yaml composed onto the base config (retrain ablations and
                  baselines with a teacher of their own), or None: the full model's runs
  executor        the fdl.deploy.executor.ExecutorConfig flags it sets (use_force_correction,
                  use_delay_correction, direct_chunks, prediction); the rest: the deploy section
  student_input   the student's wrench history: measured (the episode's own) | zeroed (a measured
                  zero, fdl.conventions.normalizer.measured_zero_history) | shuffled (another
                  episode's, fdl.deploy.wrench_bank)
  reference_mode  how teacher queries run: agnostic (the learned agnostic mode) | zero_wrench (on a
                  measured-zero wrench) | conditioned (on the wrench history: direct execution)
  package         the method's own package under fdl/methods/ (PACKAGES), or None: the core's code
                  alone. The core (data, models, targets, stages, deploy) knows ForceDelta and the
                  plain chunk-executing teacher; a package adds its method's needs (a chunk sampler,
                  a network, its training) behind the interfaces the core calls
                  (fdl.deploy.chunk_sampler, the stage-1 architecture registry `network_package`),
                  reached only through `package(name)`.

Adding an execution ablation is one row; adding a retrained one is one row plus its overlay file.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from types import ModuleType

from fdl.runs import STAGES

KINDS = ("full", "execution", "retrain", "baseline")
GROUPS = ("main", "execution", "supervision")
STUDENT_INPUTS = ("measured", "zeroed", "shuffled")
REFERENCE_MODES = ("agnostic", "zero_wrench", "conditioned")
PACKAGES = (
    "implicit_rdp",
    "rtc",
    "rtc_trained",
)  # fdl/methods/<package>/: each method with code of its own
NETWORK_PACKAGES = (
    "implicit_rdp",
    "rtc_trained",
)  # those that train a stage-1 network of their own
# model.architecture of the core's temporal teacher; any other names its package
CORE_ARCHITECTURE = "teacher"
EXECUTOR_FLAGS = ("use_force_correction", "use_delay_correction", "direct_chunks", "prediction")


@dataclass(frozen=True)
class Method:
    """One method (see the module doc for the columns)."""

    name: str
    kind: str
    label: str
    group: str
    deploys: str
    overlay: str | None = None
    executor: dict = field(default_factory=dict)
    student_input: str = "measured"
    reference_mode: str = "agnostic"
    package: str | None = None

    def __post_init__(self):
        for column, value, valid in (
            ("kind", self.kind, KINDS),
            ("group", self.group, GROUPS),
            ("deploys", self.deploys, STAGES),
            ("student_input", self.student_input, STUDENT_INPUTS),
            ("reference_mode", self.reference_mode, REFERENCE_MODES),
            ("package", self.package, (None, *PACKAGES)),
        ):
            if value not in valid:
                raise ValueError(f"method {self.name!r}: {column}={value!r} is not one of {valid}")
        unknown = sorted(set(self.executor) - set(EXECUTOR_FLAGS))
        if unknown:
            raise ValueError(
                f"method {self.name!r}: unknown executor flags {unknown}; valid: {EXECUTOR_FLAGS}"
            )
        if self.package is not None and not self.executor.get("direct_chunks"):
            raise ValueError(
                f"method {self.name!r}: the methods of a package execute their chunks directly"
            )
        if (self.kind == "retrain") > (self.overlay is not None) or (
            self.kind in ("full", "execution") and self.overlay is not None
        ):
            raise ValueError(
                f"method {self.name!r}: a retrain ablation needs an overlay, the full method and "
                "the execution ablations run the full model's runs without one"
            )


_OFF = {"use_force_correction": False, "use_delay_correction": False}
_DIRECT = {**_OFF, "direct_chunks": True}

_ROWS = (
    Method(
        "no_force_vla",
        "baseline",
        "No-force VLA (pi0.5-like)",
        "main",
        "stage1",
        "baselines/no_force_vla",
        _DIRECT,
        reference_mode="conditioned",
    ),
    Method(
        "forcevla",
        "baseline",
        "ForceVLA",
        "main",
        "stage1",
        "baselines/forcevla",
        _DIRECT,
        reference_mode="conditioned",
    ),
    Method(
        "ta_vla",
        "baseline",
        "TA-VLA",
        "main",
        "stage1",
        "baselines/ta_vla",
        _DIRECT,
        reference_mode="conditioned",
    ),
    Method(
        "implicit_rdp",
        "baseline",
        "ImplicitRDP",
        "main",
        "stage1",
        "baselines/implicit_rdp",
        _DIRECT,
        reference_mode="conditioned",
        package="implicit_rdp",
    ),
    Method(
        "temporal_teacher",
        "baseline",
        "Temporal Teacher",
        "main",
        "stage1",
        None,
        _DIRECT,
        reference_mode="conditioned",
    ),
    Method(
        "rtc",
        "baseline",
        "Real-time chunking (on the Temporal Teacher)",
        "main",
        "stage1",
        None,
        _DIRECT,
        reference_mode="conditioned",
        package="rtc",
    ),
    Method(
        "rtc_trained",
        "baseline",
        "Training-time RTC",
        "main",
        "stage1",
        "baselines/rtc_trained",
        _DIRECT,
        reference_mode="conditioned",
        package="rtc_trained",
    ),
    Method(
        "a2c2",
        "baseline",
        "A2C2 (correction head without force)",
        "main",
        "stage3",
        "baselines/a2c2",
        {"prediction": "combined"},
        reference_mode="conditioned",
    ),
    Method("full", "full", "ForceDelta-VLA (full)", "main", "stage3"),
    Method(
        "reference_only", "execution", "Reference action only", "execution", "stage2", None, _OFF
    ),
    Method(
        "no_force_correction",
        "execution",
        "w/o force correction",
        "execution",
        "stage3",
        None,
        {"use_force_correction": False},
    ),
    Method(
        "no_delay_correction",
        "execution",
        "w/o learned delay correction",
        "execution",
        "stage3",
        None,
        {"use_delay_correction": False},
    ),
    Method(
        "zeroed_correction_input",
        "execution",
        "Zeroed correction input",
        "execution",
        "stage3",
        student_input="zeroed",
    ),
    Method(
        "shuffled_correction_input",
        "execution",
        "Shuffled correction input",
        "execution",
        "stage3",
        student_input="shuffled",
    ),
    Method(
        "demo_target",
        "retrain",
        "Demonstration-derived correction target",
        "supervision",
        "stage3",
        "ablations/demo_target",
    ),
    Method(
        "zero_wrench_query",
        "retrain",
        "Zero-wrench teacher query",
        "supervision",
        "stage3",
        "ablations/zero_wrench_query",
        reference_mode="zero_wrench",
    ),
    Method(
        "no_schedule_replay",
        "retrain",
        "w/o schedule replay",
        "supervision",
        "stage3",
        "ablations/no_schedule_replay",
    ),
    Method(
        "single_head",
        "retrain",
        "Single combined-correction head",
        "supervision",
        "stage3",
        "ablations/single_head",
        {"prediction": "combined"},
    ),
    Method(
        "full_action",
        "retrain",
        "Fast full-action distillation",
        "supervision",
        "stage3",
        "ablations/full_action",
        {"prediction": "full_action"},
    ),
)
METHODS: dict[str, Method] = {m.name: m for m in _ROWS}
NAMES: tuple[str, ...] = tuple(METHODS)


def method(name: str) -> Method:
    """The row of a method; an unknown name is a KeyError listing the valid ones."""
    try:
        return METHODS[name]
    except KeyError:
        raise KeyError(f"unknown method {name!r}; choose from {list(NAMES)}") from None


def package(name: str) -> ModuleType:
    """fdl.methods.<name> (one of PACKAGES), imported on first use: the registry through which the
    core reaches a method's own code without importing it (its face lists what it provides)."""
    if name not in PACKAGES:
        raise KeyError(f"no method package {name!r}; the packages are {PACKAGES}")
    return importlib.import_module(f"{__name__}.{name}")


def network_package(architecture: str) -> ModuleType | None:
    """The package that owns a stage-1 `model.architecture` (its Network, TrainingModule,
    DataModule), or None for the core's temporal teacher."""
    return None if architecture == CORE_ARCHITECTURE else package(architecture)
