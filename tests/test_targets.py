"""Paired targets on real extracted samples: the target identity, Gamma, zero delay at
t_k = t, the cache."""

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from fdl.config import compose
from fdl.config.schema import ScheduleConfig
from fdl.conventions.layout import PER_ARM, WRENCH_PER_ARM
from fdl.data.schedule import Schedule, sample_schedule
from fdl.data.windows import episode_windows, states_at
from fdl.models.language import InstructionTokenizer
from fdl.models.temporal_teacher import TemporalTeacher
from fdl.targets.extract import cache_key, ensure_targets, extract_episode, load_shard
from sim.recorder import RecorderConfig, record_episode

IMAGE = 16


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    cfg = compose(
        ["smoke"],
        [
            f"data.image_size={IMAGE}",
            "model.d_model=16",
            "model.horizon=20",
            "schedule.correction_hz=50.0",
            "targets.batch_size=64",
        ],
    )
    episode = record_episode(
        "usb_insertion", seed=0, config=RecorderConfig.with_image_size(IMAGE)
    ).episode
    windows = episode_windows(
        episode,
        tuple(cfg.data.cameras),
        cfg.model.horizon,
        cfg.data.force_history_s,
        cfg.data.control_hz,
        cfg.data.image_hz,
    )
    vocab = InstructionTokenizer.from_instructions([episode.instruction]).vocab
    teacher = TemporalTeacher.from_config(cfg, vocab, 1, 2)
    flat = torch.from_numpy(windows.actions[windows.action_mask])
    teacher.normalizer.fit(
        torch.from_numpy(windows.state), flat, torch.from_numpy(windows.force[:, -1])
    )
    with torch.no_grad():  # make the adapter and null token matter, as after stage 2
        teacher.adapter.w_out.weight.normal_(0, 0.1)
    return cfg, episode, windows, teacher.eval()


def test_target_identity_holds_on_extracted_samples(setup):
    cfg, episode, windows, teacher = setup
    s = extract_episode(teacher, episode, windows, cfg)
    assert len(s["time"]) > 100 and s["force_target"].shape[1:] == (cfg.student.K, 9)
    lhs = s["reference"] + s["force_target"] + s["delay_target"]
    torch.testing.assert_close(lhs, s["cond"] + s["gamma"], atol=1e-5, rtol=0)
    torch.testing.assert_close(s["full_target"], s["cond"] + s["gamma"])
    assert s["force_target"].abs().max() > 1e-4  # conditioned and agnostic modes really differ


@pytest.fixture(scope="module")
def two_arms():
    """A recorded plug_insertion episode (two arms, three cameras) and a fitted two-arm teacher."""
    torch.manual_seed(0)
    cfg = compose(
        ["smoke"],
        [
            "task.name=plug_insertion",
            f"data.image_size={IMAGE}",
            "model.d_model=16",
            "model.horizon=20",
            "schedule.correction_hz=50.0",
            "targets.batch_size=64",
        ],
    )
    episode = record_episode(
        "plug_insertion", seed=0, config=RecorderConfig.with_image_size(IMAGE)
    ).episode
    windows = episode_windows(
        episode,
        tuple(cfg.data.cameras),
        cfg.model.horizon,
        cfg.data.force_history_s,
        cfg.data.control_hz,
        cfg.data.image_hz,
    )
    vocab = InstructionTokenizer.from_instructions([episode.instruction]).vocab
    teacher = TemporalTeacher.from_config(cfg, vocab, 2, len(cfg.data.cameras))
    flat = torch.from_numpy(windows.actions[windows.action_mask])
    teacher.normalizer.fit(
        torch.from_numpy(windows.state), flat, torch.from_numpy(windows.force[:, -1])
    )
    with torch.no_grad():
        teacher.adapter.w_out.weight.normal_(0, 0.1)
    return cfg, episode, windows, teacher.eval()


def test_two_arms_the_target_identity_holds_per_arm(two_arms):
    cfg, episode, windows, teacher = two_arms
    assert episode.n_arms == 2 and list(cfg.data.cameras) == ["external", "a0_wrist", "a1_wrist"]
    s = extract_episode(teacher, episode, windows, cfg)
    assert s["force_target"].shape[1:] == (cfg.student.K, 18) and s["force"].shape[-1] == 12
    lhs = s["reference"] + s["force_target"] + s["delay_target"]
    for arm in (0, 1):
        cols = slice(9 * arm, 9 * arm + 9)
        torch.testing.assert_close(
            lhs[..., cols], (s["cond"] + s["gamma"])[..., cols], atol=1e-5, rtol=0
        )
        # each arm's chunk differs between the modes
        assert s["force_target"][..., cols].abs().max() > 1e-4
    # Gamma per arm: each arm's own normalized TCP offset between t and t_k
    p_t = states_at(episode, s["time"].numpy())[0]
    p_k = states_at(episode, s["query_time"][s["query"]].numpy())[0]
    for arm in (0, 1):
        expected = (
            torch.from_numpy(p_t[:, arm] - p_k[:, arm]).float()
            / teacher.normalizer.action_std[arm * PER_ARM : arm * PER_ARM + 3]
        )
        torch.testing.assert_close(
            s["gamma"][:, 0, 9 * arm : 9 * arm + 3], expected, atol=1e-4, rtol=1e-4
        )


def test_gamma_translation_is_the_normalized_state_offset(setup):
    cfg, episode, windows, teacher = setup
    s = extract_episode(teacher, episode, windows, cfg)
    p_t = states_at(episode, s["time"].numpy())[0][:, 0]
    p_k = states_at(episode, s["query_time"][s["query"]].numpy())[0][:, 0]
    expected = torch.from_numpy(p_t - p_k).float() / teacher.normalizer.action_std[:3]
    for j in range(cfg.student.K):
        torch.testing.assert_close(s["gamma"][:, j, :3], expected, atol=1e-4, rtol=1e-4)


def test_delay_target_vanishes_when_the_reference_is_queried_at_t(setup):
    cfg, episode, windows, teacher = setup
    current = OmegaConf.merge(cfg, {"schedule": {"current_only": True}})
    s = extract_episode(teacher, episode, windows, current)
    assert torch.equal(s["query_time"][s["query"]], s["time"])
    assert s["delay_target"].abs().max() < 1e-4
    assert s["gamma"].abs().max() < 1e-4


def test_zero_wrench_query_changes_the_reference_source_only(setup):
    cfg, episode, windows, teacher = setup
    base = extract_episode(teacher, episode, windows, cfg)
    zero = extract_episode(
        teacher, episode, windows, OmegaConf.merge(cfg, {"targets": {"reference": "zero_wrench"}})
    )
    # conditioned query unchanged
    torch.testing.assert_close(zero["cond"], base["cond"], atol=1e-5, rtol=0)
    assert (
        zero["reference"] - base["reference"]
    ).abs().max() > 1e-3  # A_ref from the zero-wrench query
    torch.testing.assert_close(zero["timing"], base["timing"])  # same schedule


def test_sample_pair_equals_two_separate_samples(setup):
    _, _, windows, teacher = setup
    b = 3
    images = torch.from_numpy(windows.images[:b])
    tokens, mask = teacher.encode_instructions(["insert the usb plug into the port"] * b)
    prefix = teacher.encode_prefix(images, tokens, mask)
    state = teacher.normalizer.normalize_states(torch.from_numpy(windows.state[:b]))
    force = torch.randn(b, 11, WRENCH_PER_ARM)
    fmask = torch.ones(b, 11, dtype=torch.bool)
    eps = torch.randn(b, teacher.horizon, PER_ARM)
    cond, ref = teacher.sample_pair(prefix, state, (force, fmask), eps)
    torch.testing.assert_close(
        cond, teacher.sample(prefix, state, (force, fmask), eps, "conditioned"), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(
        ref, teacher.sample(prefix, state, None, eps, "agnostic"), atol=1e-5, rtol=0
    )


def test_schedule_is_saved_with_the_targets_and_replays_identically(setup, tmp_path):
    cfg, episode, windows, teacher = setup
    cfg = OmegaConf.merge(cfg, {"run": {"root": str(tmp_path)}})
    ckpt = tmp_path / "teacher.ckpt"
    torch.save(teacher.state_dict(), ckpt)
    out = ensure_targets(cfg, teacher, ckpt, {0: episode}, {0: windows}, progress=False)
    shard_path = out / f"episode_{episode.seed:06d}.pt"
    stamp = shard_path.stat().st_mtime_ns
    saved = Schedule.from_dict(
        {k: v.numpy() for k, v in load_shard(out, episode.seed)["schedule"].items()}
    )
    again = sample_schedule(
        windows.time,
        float(episode["action/time"][-1]),
        ScheduleConfig.from_mapping(cfg.schedule),
        seed=(cfg.targets.schedule_seed, episode.seed),
        image_hz=cfg.data.image_hz,
    )
    np.testing.assert_array_equal(saved.query_time, again.query_time)
    np.testing.assert_array_equal(saved.selected_query, again.selected_query)
    # Unchanged config: the cache is reused as it is; another schedule seed gets its own cache.
    assert ensure_targets(cfg, teacher, ckpt, {0: episode}, {0: windows}, progress=False) == out
    assert shard_path.stat().st_mtime_ns == stamp
    other = OmegaConf.merge(cfg, {"targets": {"schedule_seed": 1}})
    assert cache_key(other, ckpt)[0] != out.name


def test_zero_wrench_references_receive_the_normalized_physical_zero(setup, monkeypatch):
    cfg, episode, windows, teacher = setup
    norm = teacher.normalizer
    # so the normalized 0 (the training-mean wrench) would differ
    assert norm.wrench_mean.abs().max() > 0.05
    seen = []
    force_token = teacher.force_token

    def spy(force, mask, mode, batch_size):
        if force is not None:
            seen.append((force.clone(), mask.clone()))
        return force_token(force, mask, mode, batch_size)

    monkeypatch.setattr(teacher, "force_token", spy)
    s = extract_episode(
        teacher, episode, windows, OmegaConf.merge(cfg, {"targets": {"reference": "zero_wrench"}})
    )
    zero = norm.normalize_wrenches(torch.zeros(WRENCH_PER_ARM))
    measured = [(f, m) for f, m in seen if torch.allclose(f, zero.expand_as(f), rtol=0, atol=1e-6)]
    conditioned = [
        f for f, _ in seen if not torch.allclose(f, zero.expand_as(f), rtol=0, atol=1e-6)
    ]
    n_chunks = -(-len(s["time"]) // cfg.targets.batch_size)
    assert len(measured) == 1 + n_chunks  # A_k^ref once, then ref_{t|k} in every batched chunk
    assert all(m.all() for _, m in measured)
    # the recorded histories of cond_{t|k}
    torch.testing.assert_close(torch.cat(conditioned), s["force"])
    torch.testing.assert_close(
        norm.unnormalize_wrenches(measured[0][0]),
        torch.zeros_like(measured[0][0]),
        rtol=0,
        atol=1e-5,
    )


def test_the_cache_key_carries_the_targets_format(setup, tmp_path, monkeypatch):
    from fdl.targets import extract

    cfg, _, _, teacher = setup
    ckpt = tmp_path / "teacher.ckpt"
    torch.save(teacher.state_dict(), ckpt)
    key, spec = cache_key(cfg, ckpt)
    # 1 fed the normalized 0 as the zero-wrench query
    assert spec["format"] == extract.TARGETS_FORMAT >= 2
    monkeypatch.setattr(extract, "TARGETS_FORMAT", extract.TARGETS_FORMAT + 1)
    assert cache_key(cfg, ckpt)[0] != key


def test_processes_needing_the_same_targets_take_turns_and_extract_each_episode_once(
    setup, tmp_path, monkeypatch
):
    import fcntl
    import os
    import threading

    import fdl.targets.extract as extract

    cfg, episode, windows, teacher = setup
    cfg = OmegaConf.merge(cfg, {"run": {"root": str(tmp_path)}})
    ckpt = tmp_path / "teacher.ckpt"
    torch.save(teacher.state_dict(), ckpt)
    calls = []
    monkeypatch.setattr(
        extract, "extract_episode", lambda *args: calls.append(args) or extract_episode(*args)
    )
    out = tmp_path / "targets" / cache_key(cfg, ckpt)[0]
    out.mkdir(parents=True)
    holder = os.open(out / extract.EXTRACT_LOCK, os.O_RDWR | os.O_CREAT)  # another rank, extracting
    fcntl.flock(holder, fcntl.LOCK_EX)
    waiting = threading.Thread(
        target=ensure_targets, args=(cfg, teacher, ckpt, {0: episode}, {0: windows}, False)
    )
    waiting.start()
    waiting.join(0.5)
    assert waiting.is_alive() and not calls  # it waits for the holder
    torch.save(
        extract_episode(teacher, episode, windows, cfg), out / f"episode_{episode.seed:06d}.pt"
    )
    os.close(holder)  # the holder is done
    waiting.join(60)
    # it used the holder's shard
    assert not waiting.is_alive() and not calls and (out / "targets.json").is_file()


def test_a_target_shard_is_written_with_its_digest_and_refused_once_changed(tmp_path):
    from fdl.digests import DigestError, verify
    from fdl.targets.extract import _save_atomic, load_shard

    path = tmp_path / "episode_000007.pt"
    _save_atomic(path, {"force_target": torch.arange(12.0).view(3, 4)})
    assert verify(path, "") and load_shard(tmp_path, 7)["force_target"].equal(
        torch.arange(12.0).view(3, 4)
    )
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte
    path.write_bytes(bytes(data))
    with pytest.raises(
        DigestError,
        match=r"episode_000007.pt is not the file that was written.*extract that episode",
    ):
        load_shard(tmp_path, 7)
