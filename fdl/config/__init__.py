"""Run configuration: the structured schema, overlay composition and key=value overrides.

    cfg = compose(["smoke", "tasks/usb_insertion", "baselines/forcevla"], ["model.d_model=64"])

Overlays merge left to right onto configs/base.yaml; names are looked up in configs/ (with or
without `.yaml`, with or without their folder: profiles/, tasks/, ablations/, baselines/) and any
existing file path works too. Unknown keys and wrong types raise ConfigError
naming the key and, for a typo, the closest valid key; a value out of its key's range or choices
(fdl.config.checks) raises ConfigError naming the key, the value and what is valid. Only OmegaConf's
own `${a.b}` interpolation exists: no resolver evaluates config text.
"""

from __future__ import annotations

import difflib
import os
from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import (
    ConfigKeyError,
    MissingMandatoryValue,
    OmegaConfBaseException,
    ValidationError,
)

from fdl.config import checks
from fdl.config.schema import Config
from sim import TASKS, task_cameras

METHOD_OVERLAY_FOLDERS = (
    "ablations",
    "baselines",
)  # configs/<folder>/<name>.yaml: a method's own overlay
OVERLAY_FOLDERS = ("profiles", "tasks", *METHOD_OVERLAY_FOLDERS)


class ConfigError(ValueError):
    """A configuration that cannot be used as written."""


def config_dir() -> Path:
    """configs/ of the checkout (override with FDL_CONFIG_DIR)."""
    return Path(os.environ.get("FDL_CONFIG_DIR", Path(__file__).resolve().parents[2] / "configs"))


def available_overlays() -> list[str]:
    root = config_dir()
    return sorted(
        str(p.relative_to(root).with_suffix(""))
        for f in OVERLAY_FOLDERS
        for p in (root / f).glob("*.yaml")
    )


def overlay_path(name: str) -> Path:
    """Resolve an overlay name (`smoke`, `profiles/smoke`, `tasks/usb_insertion.yaml`)
    or path to a file."""
    direct = Path(name)
    if direct.suffix in (".yaml", ".yml") and direct.is_file():
        return direct
    if direct.exists() and (direct.is_dir() or direct.suffix not in ("", ".yaml", ".yml")):
        raise ConfigError(
            f"overlay {name!r} exists but is not a .yaml file; pass an overlay file or an overlay "
            f"name (available: {available_overlays()})"
        )
    root, stem = config_dir(), name.removesuffix(".yaml")
    candidates = [root / f"{stem}.yaml"] + [
        root / folder / f"{stem}.yaml" for folder in OVERLAY_FOLDERS
    ]
    found = [c for c in candidates if c.is_file()]
    if len(found) > 1:
        raise ConfigError(
            f"overlay {name!r} is ambiguous: {[str(f.relative_to(root)) for f in found]}; name "
            "its folder"
        )
    if not found:
        by_name = {Path(o).name: o for o in available_overlays()}
        close = [
            by_name.get(c, c)
            for c in difflib.get_close_matches(Path(stem).name, list(by_name), n=3, cutoff=0.6)
        ]
        hint = f"; did you mean {close}?" if close else f"; available: {available_overlays()}"
        raise ConfigError(f"no overlay named {name!r} in {root}{hint}")
    return found[0]


def _explain(err: OmegaConfBaseException, cfg: DictConfig, source: str) -> ConfigError:
    key = getattr(err, "full_key", None) or "?"
    if isinstance(err, ConfigKeyError):
        parent_key, _, leaf = key.rpartition(".")
        parent = OmegaConf.select(cfg, parent_key) if parent_key else cfg
        valid = list(parent.keys()) if isinstance(parent, DictConfig) else []
        close = difflib.get_close_matches(leaf, valid, n=1, cutoff=0.5)
        prefix = f"{parent_key}." if parent_key else ""
        hint = f"did you mean '{prefix}{close[0]}'?" if close else f"valid keys here: {valid}"
        return ConfigError(f"unknown config key '{key}' in {source}; {hint}")
    if isinstance(err, ValidationError):
        return ConfigError(
            f"wrong type for config key '{key}' in {source}: {err.msg.splitlines()[0]}"
        )
    return ConfigError(f"bad config key '{key}' in {source}: {err.msg}")


def _load_overlay(path: Path) -> DictConfig:
    """An overlay file as a mapping of config keys (its top level must be a mapping)."""
    try:
        layer = OmegaConf.load(path)
    except Exception as err:  # YAML syntax errors come from several libraries
        raise ConfigError(f"overlay {path} is not valid YAML: {str(err).splitlines()[0]}") from None
    if not isinstance(layer, DictConfig):
        raise ConfigError(
            f"overlay {path} holds a YAML {type(layer).__name__.removesuffix('Config').lower()} "
            "at its top level; an overlay is a mapping of config keys, e.g. `model: "
            "{d_model: 64}`"
        )
    return layer


def compose(
    overlays: list[str] | tuple[str, ...] = (), overrides: list[str] | tuple[str, ...] = ()
) -> DictConfig:
    """The validated run configuration: schema <- base.yaml <- overlays <- key=value overrides."""
    cfg = OmegaConf.structured(Config)
    layers = [
        (str(p), _load_overlay(p))
        for p in [config_dir() / "base.yaml", *map(overlay_path, overlays)]
    ]
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value")
    if overrides:
        layers.append(("command-line overrides", OmegaConf.from_dotlist(list(overrides))))
    for source, layer in layers:
        try:
            cfg = OmegaConf.merge(cfg, layer)
        except OmegaConfBaseException as err:
            raise _explain(err, cfg, source) from None
    try:
        OmegaConf.resolve(cfg)
    except (OmegaConfBaseException, MissingMandatoryValue) as err:
        raise ConfigError(f"cannot resolve config: {err}") from None
    if (
        cfg.data.cameras is None and cfg.task.name in TASKS
    ):  # an unknown task is reported by the checks below
        cfg.data.cameras = list(task_cameras(cfg.task.name))
    invalid = checks.problems(Config, cfg)
    if invalid:
        raise ConfigError("; ".join(invalid))
    return cfg


def for_task(cfg: DictConfig, task: str) -> DictConfig:
    """cfg with task.name = task; cameras that are the config's task's own (data.cameras: null)
    become the new task's (a two-arm task renders a second wrist camera), any other
    camera list is kept."""
    follows = cfg.data.cameras is None or list(cfg.data.cameras) == list(
        task_cameras(cfg.task.name)
    )
    update = {"task": {"name": task}}
    if follows:
        update["data"] = {"cameras": list(task_cameras(task))}
    return OmegaConf.merge(cfg, update)


def split_cli(args: list[str]) -> tuple[list[str], list[str]]:
    """Split command-line words into overlays and key=value overrides (order kept within each)."""
    overrides = [a for a in args if "=" in a]
    return [a for a in args if "=" not in a], overrides


def to_yaml(cfg: DictConfig) -> str:
    return OmegaConf.to_yaml(cfg, resolve=True)
