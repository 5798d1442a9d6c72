"""Config composition: overlays, overrides and the errors that name the offending key."""

import pytest

from fdl.config import ConfigError, available_overlays, compose, split_cli


def test_base_is_a_complete_run_and_overlays_compose_left_to_right():
    base = compose()
    assert base.run.profile == "small" and base.model.force_encoder == "tcn"
    cfg = compose(["smoke", "tasks/cabinet_opening", "baselines/forcevla"], ["model.d_model=48", "data.episodes=3"])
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
        ([], ["model.d_modle=3"], "unknown config key 'model.d_modle'.*did you mean 'model.d_model'"),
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
    with pytest.raises(ConfigError, match=r"model.expert_layer.*bad.yaml.*did you mean 'model.expert_layers'"):
        compose([str(bad)])


def test_a_value_left_missing_is_an_error(tmp_path, monkeypatch):
    (tmp_path / "base.yaml").write_text("task:\n  name: usb_insertion\n")  # a base that forgets run.profile
    monkeypatch.setenv("FDL_CONFIG_DIR", str(tmp_path))
    with pytest.raises(ConfigError, match=r"without a value.*run.profile"):
        compose()


def test_no_resolver_can_evaluate_config_text():
    with pytest.raises(ConfigError):
        compose([], ["run.root=${eval:'1+1'}"])


def test_cli_words_split_into_overlays_and_overrides():
    assert split_cli(["smoke", "a.b=1", "tasks/x", "c=2"]) == (["smoke", "tasks/x"], ["a.b=1", "c=2"])
