"""Config composition: overlays, overrides and the errors that name the offending key."""

import pytest

from fdl.config import ConfigError, available_overlays, compose, split_cli


def test_base_is_a_complete_run_and_overlays_compose_left_to_right():
    base = compose()
    assert base.run.profile == "small" and base.model.force_encoder == "tcn"
    cfg = compose(
        ["smoke", "tasks/cabinet_opening", "baselines/forcevla"],
        ["model.d_model=48", "data.episodes=3"],
    )
    assert cfg.run.profile == "smoke" and cfg.task.name == "cabinet_opening"
    assert cfg.model.force_encoder == "instant" and cfg.run.teacher == "forcevla"
    assert cfg.model.d_model == 48 and cfg.data.episodes == 3
    assert cfg.model.n_heads == 2  # from the smoke profile, untouched by later layers


def test_every_shipped_overlay_composes():
    for name in available_overlays():
        compose([name])


@pytest.mark.parametrize(
    "overlays, overrides, message",
    [
        (
            [],
            ["model.d_modle=3"],
            "unknown config key 'model.d_modle'.*did you mean 'model.d_model'",
        ),
        ([], ["stage1.lr=fast"], "wrong type for config key 'stage1.lr'"),
        ([], ["data.episodes"], "not of the form key=value"),
        (["smok"], [], "no overlay named 'smok'.*profiles/smoke"),
    ],
)
def test_bad_configs_fail_with_a_message_naming_the_key(overlays, overrides, message):
    with pytest.raises(ConfigError, match=message):
        compose(overlays, overrides)


def test_an_overlay_file_with_a_typo_is_reported_with_its_path(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  expert_layer: 3\n")
    with pytest.raises(
        ConfigError, match=r"model.expert_layer.*bad.yaml.*did you mean 'model.expert_layers'"
    ):
        compose([str(bad)])


def test_a_base_that_omits_keys_gets_the_schema_defaults(tmp_path, monkeypatch):
    (tmp_path / "base.yaml").write_text("task:\n  name: usb_insertion\n")
    monkeypatch.setenv("FDL_CONFIG_DIR", str(tmp_path))
    assert compose().run.profile == "small"


def _plain(node):
    """A config container with tuples as lists (the schema's tuple defaults are YAML lists)."""
    if isinstance(node, dict):
        return {k: _plain(v) for k, v in node.items()}
    return [_plain(v) for v in node] if isinstance(node, (list, tuple)) else node


def test_base_yaml_states_exactly_the_schema_defaults():
    from omegaconf import OmegaConf

    from fdl.config import config_dir
    from fdl.config.schema import Config

    schema = _plain(OmegaConf.to_container(OmegaConf.structured(Config)))
    base = _plain(OmegaConf.to_container(OmegaConf.load(config_dir() / "base.yaml")))
    assert base == schema
    composed = _plain(OmegaConf.to_container(compose()))
    assert schema["data"]["cameras"] is None and composed["data"]["cameras"] == [
        "external",
        "a0_wrist",
    ]
    # null in the schema: the task's cameras, filled in by compose
    composed["data"]["cameras"] = None
    assert composed == schema


def test_the_cameras_follow_the_task_unless_the_config_names_them():
    from fdl.config import for_task

    assert list(compose(["smoke"], ["task.name=plug_insertion"]).data.cameras) == [
        "external",
        "a0_wrist",
        "a1_wrist",
    ]
    usb = compose(["smoke"], [])
    assert list(for_task(usb, "drawer_opening").data.cameras) == [
        "external",
        "a0_wrist",
        "a1_wrist",
    ]
    assert list(for_task(for_task(usb, "drawer_opening"), "usb_insertion").data.cameras) == [
        "external",
        "a0_wrist",
    ]
    external_only = compose(["smoke"], ["data.cameras=[external]"])
    assert list(for_task(external_only, "plug_insertion").data.cameras) == [
        "external"
    ]  # the user's choice stays


def test_deployment_settings_take_the_schema_defaults():
    from fdl.deploy.executor import ExecutorConfig
    from fdl.deploy.loop import AgentConfig

    cfg = compose()
    assert AgentConfig() == AgentConfig.from_run_config(cfg)
    assert ExecutorConfig() == ExecutorConfig.from_run_config(cfg)
    smoke = compose(["smoke"], ["deploy.student_latency_s=0.01", "deploy.clip_rotation_deg=2.0"])
    assert AgentConfig.from_run_config(smoke).student_latency_s == 0.01
    assert (
        ExecutorConfig.from_run_config(smoke, use_force_correction=False).clip_rotation_deg == 2.0
    )


def test_no_resolver_can_evaluate_config_text():
    with pytest.raises(ConfigError):
        compose([], ["run.root=${eval:'1+1'}"])


def test_cli_words_split_into_overlays_and_overrides():
    assert split_cli(["smoke", "a.b=1", "tasks/x", "c=2"]) == (
        ["smoke", "tasks/x"],
        ["a.b=1", "c=2"],
    )


@pytest.mark.parametrize(
    "override, message",
    [
        ("stage1.max_steps=-5", r"^stage1.max_steps=-5 is invalid: must be >= 1$"),
        ("data.batch_size=0", r"^data.batch_size=0 is invalid: must be >= 1$"),
        (
            "model.force_encoder=bogus",
            r"model.force_encoder='bogus' is invalid: must be one of \['tcn', 'instant'",
        ),
        ("data.val_fraction=1.5", r"^data.val_fraction=1.5 is invalid: must be in \(0, 1\)$"),
        ("data.val_fraction=0", r"data.val_fraction=0.0 is invalid: must be in \(0, 1\)"),
        ("stage2.lr=nan", r"stage2.lr=nan is invalid: must be a finite number > 0"),
        ("run.seed=-1", r"run.seed=-1 is invalid: must be in \[0, 4.29497e\+09\]"),
        ("run.variant=a/b", r"run.variant='a/b' is invalid: must be a name"),
        (
            "data.cameras=[external,external]",
            r"data.cameras=.* is invalid: must be a non-empty list of distinct names",
        ),
        (
            "model.tcn.dilations=[1,0]",
            r"model.tcn.dilations=\[1, 0\] is invalid: every element must be >= 1",
        ),
        ("trainer.precision=17", r"trainer.precision='17' is invalid: must be one of"),
        ("deploy.time_limit_s=0", r"deploy.time_limit_s=0.0 is invalid: must be > 0 \(or null\)"),
        ("task.name=usb", r"task.name='usb' is invalid: must be one of \[.*'usb_insertion'"),
        ("schedule.period_min_s=-1", r"schedule.period_min_s must be finite and > 0, got -1"),
        ("student.heads=three", r"student.heads='three' is not one of"),
        (
            "model.d_model=30",
            r"model.d_model must be divisible by model.n_heads \(got model.d_model=30, "
            r"model.n_heads=4\)",
        ),
        ("model.vision_tokens=5", r"model.vision_tokens must be a square number"),
        ("deploy.student_hz=30", r"deploy.student_hz must divide data.control_hz"),
    ],
)
def test_out_of_range_values_are_one_line_errors_naming_key_value_and_valid_range(
    override, message
):
    with pytest.raises(ConfigError, match=message) as info:
        compose([], [override])
    assert "\n" not in str(info.value)


def test_every_schema_key_declares_its_valid_values():
    import dataclasses
    import typing

    from fdl.config import checks
    from fdl.config.schema import Config

    def leaves(cls, prefix=""):
        types = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            tp = types[f.name]
            if isinstance(tp, type) and dataclasses.is_dataclass(tp):
                if not hasattr(
                    tp, "from_mapping"
                ):  # sections with from_mapping validate themselves
                    yield from leaves(tp, f"{prefix}{f.name}.")
            else:
                yield f"{prefix}{f.name}", f.metadata.get(checks.RULE, "undeclared"), tp

    undeclared = [
        key
        for key, rule, tp in leaves(Config)
        if rule == "undeclared" or (rule is None and tp is not bool)
    ]
    assert not undeclared


def test_an_overlay_that_is_not_a_mapping_or_not_a_yaml_file_is_a_clear_error(tmp_path):
    listed = tmp_path / "listed.yaml"
    listed.write_text("- model.d_model: 64\n")
    with pytest.raises(
        ConfigError,
        match=r"listed.yaml holds a YAML list at its top level; an overlay is a mapping",
    ):
        compose([str(listed)])
    text = tmp_path / "notes.txt"
    text.write_text("model: {d_model: 64}\n")
    with pytest.raises(ConfigError, match=r"overlay '.*notes.txt' exists but is not a .yaml file"):
        compose([str(text)])
    with pytest.raises(ConfigError, match="exists but is not a .yaml file"):
        compose([str(tmp_path)])
