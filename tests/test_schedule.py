"""Asynchronous schedule replay (docs/architecture.md sec. 5): determinism, timeline, selection,
interpolation, features."""

import numpy as np
import pytest
import torch

from fdl.config.schema import ScheduleConfig
from fdl.conventions.timing import (
    TIME_EPS,
    chunk_step,
    chunk_time_index,
    interpolate_chunk,
    interpolate_chunk_at,
    interpolate_chunk_times,
    timing_features,
    timing_features_at,
)
from fdl.data.schedule import Schedule, sample_schedule, select_query

F_A = 30.0
FRAMES = np.arange(0, 300) / F_A  # a 10 s episode at 30 Hz
END = 9.99
CFG = ScheduleConfig()


def brute_force_selection(sched: Schedule, t: float) -> int:
    ok = [
        k
        for k in range(sched.n_queries)
        if sched.query_time[k] <= t + TIME_EPS and sched.ready_time[k] <= t + TIME_EPS
    ]
    return max(ok) if ok else -1


def test_same_seed_replays_identically_and_a_different_seed_differs(tmp_path):
    a = sample_schedule(FRAMES, END, CFG, seed=7)
    b = sample_schedule(FRAMES, END, CFG, seed=7)
    da, db = a.to_dict(), b.to_dict()
    assert da.keys() == db.keys()
    assert all(np.array_equal(da[k], db[k]) for k in da)
    c = sample_schedule(FRAMES, END, CFG, seed=8)
    assert c.n_queries != a.n_queries or not np.array_equal(c.query_time, a.query_time)
    assert not np.array_equal(c.noise_seed[:3], a.noise_seed[:3])
    # saved beside the targets and loaded back: the identical schedule, noise included
    np.savez(tmp_path / "schedule.npz", **da)
    with np.load(tmp_path / "schedule.npz") as f:
        loaded = Schedule.from_dict(dict(f))
    # as tensors: weights_only
    torch.save({k: torch.as_tensor(v) for k, v in da.items()}, tmp_path / "schedule.pt")
    loaded_pt = Schedule.from_dict(torch.load(tmp_path / "schedule.pt", weights_only=True))
    for other in (loaded, loaded_pt):
        assert all(np.array_equal(da[k], v) for k, v in other.to_dict().items())
        assert other.config == CFG
        assert torch.equal(other.noise(3, (50, 10)), a.noise(3, (50, 10)))


def test_noise_is_per_query_and_independent_of_the_timing_distributions():
    a = sample_schedule(FRAMES, END, CFG, seed=3)
    eps0, eps1 = a.noise(0, (5, 4)), a.noise(1, (5, 4))
    assert torch.equal(eps0, a.noise(0, (5, 4))) and not torch.equal(eps0, eps1)
    b = sample_schedule(FRAMES, END, ScheduleConfig(period_min_s=0.3, period_max_s=0.5), seed=3)
    assert not np.array_equal(a.query_time[:5], b.query_time[:5])
    assert np.array_equal(a.noise_seed[:5], b.noise_seed[:5])


def test_starts_lie_on_frames_serial_queries_never_overlap_and_follow_the_period_rule():
    for seed in range(5):
        s = sample_schedule(FRAMES, END, CFG, seed=seed)
        assert s.query_time[0] == FRAMES[0] and s.query_frame[0] == 0
        assert np.array_equal(s.query_time, FRAMES[s.query_frame])
        assert np.all(np.diff(s.query_time) > 0)
        assert np.all(s.query_time[1:] >= s.ready_time[:-1] - TIME_EPS)  # serial inference
        lat = s.latency
        assert (
            np.all(lat >= CFG.latency_min_s - 1e-12) and abs(lat.mean() - CFG.latency_mean_s) < 0.02
        )
        assert np.all((s.period >= CFG.period_min_s) & (s.period <= CFG.period_max_s))
        # next start = the FIRST frame at or after max(t_k + period_k, r_k)
        earliest = np.maximum(s.query_time[:-1] + s.period[:-1], s.ready_time[:-1])
        assert np.all(s.query_time[1:] >= earliest - TIME_EPS)
        assert np.all(FRAMES[s.query_frame[1:] - 1] < earliest - TIME_EPS)
        # the queries continue until no frame is left before the end
        assert FRAMES[-1] - s.query_time[-1] < CFG.period_max_s + CFG.latency_mean_s + 0.1 + 1 / F_A


def test_parallel_schedule_can_overlap_and_selection_matches_the_definition():
    cfg = ScheduleConfig(
        period_min_s=0.1, period_max_s=0.12, latency_mean_s=0.3, latency_jitter_s=0.1, serial=False
    )
    s = sample_schedule(FRAMES, END, cfg, seed=1)
    # a query started while the previous one was in flight
    assert np.any(s.query_time[1:] < s.ready_time[:-1])
    assert np.any(np.diff(s.ready_time) < 0)  # and some later query finished first
    for i in range(0, len(s), 7):
        assert s.selected_query[i] == brute_force_selection(s, s.correction_time[i])
    assert np.all(s.ready_time[s.selected_query] <= s.correction_time + TIME_EPS)


def test_selection_on_a_hand_built_timeline():
    start = np.array([0.0, 0.2, 0.4])
    ready = np.array([0.19, 0.45, 0.55])  # query 2 starts (0.4) before query 1 is ready (0.45)
    t = np.array([0.1, 0.19, 0.3, 0.42, 0.45, 0.5, 0.55, 0.9])
    expected = [-1, 0, 0, 0, 1, 1, 2, 2]  # 0.3: query 1 started but not ready; 0.42: query 2 too
    assert select_query(start, ready, t).tolist() == expected
    # a later query that finishes first wins; the older one, once ready, does not take over
    start2, ready2 = np.array([0.0, 0.1, 0.2]), np.array([0.5, 0.6, 0.3])
    assert select_query(start2, ready2, [0.29, 0.3, 0.55, 0.7]).tolist() == [-1, 2, 2, 2]
    assert select_query(start, ready, [0.19 - 0.5 * TIME_EPS]).tolist() == [
        0
    ]  # timestamp tolerance
    with pytest.raises(ValueError):
        select_query(start, start - 0.1, t)  # ready before started


def test_correction_times_before_the_first_ready_time_are_dropped_and_lie_on_the_control_grid():
    s = sample_schedule(FRAMES, END, CFG, seed=2)
    first_ready = s.ready_time.min()
    assert s.correction_time[0] >= first_ready - TIME_EPS
    # the first tick at or after it, none dropped beyond
    assert s.correction_time[0] - 0.01 < first_ready
    ticks = s.correction_time * CFG.correction_hz
    assert np.allclose(ticks, np.round(ticks), atol=1e-6)
    assert np.allclose(np.diff(s.correction_time), 0.01)
    assert abs(s.correction_time[-1] - END) < 1e-9
    assert np.all(s.selected_query >= 0)
    assert s.selected(np.array([first_ready - 0.005])).tolist() == [-1]
    assert np.array_equal(s.selected(s.correction_time), s.selected_query)
    # an episode that ends before any reference is ready has no correction times
    short = sample_schedule(FRAMES[:4], 0.1, CFG, seed=0)
    assert len(short) == 0 and short.n_queries == 1


def test_current_only_uses_a_zero_latency_query_at_every_correction_time():
    s = sample_schedule(FRAMES, END, ScheduleConfig(current_only=True), seed=0)
    assert s.correction_time[0] == 0.0 and len(s) == 1000
    assert np.array_equal(s.query_time, s.correction_time)
    assert np.array_equal(s.selected_query, np.arange(len(s)))
    assert np.all(s.cache_age() == 0) and np.all(s.timing_features() == 0)
    # the prefix comes from the latest frame at or before t
    assert np.all(FRAMES[s.query_frame] <= s.correction_time + TIME_EPS)
    assert np.all(
        s.query_frame == np.minimum(np.floor(s.correction_time * F_A + 1e-6), len(FRAMES) - 1)
    )


def test_timing_features_are_not_collinear_and_the_phase_is_the_chunk_weight():
    s = sample_schedule(FRAMES, END, CFG, seed=4)
    xi = s.timing_features()
    assert xi.shape == (len(s), 2)
    design = np.column_stack([np.ones(len(s)), xi])
    assert np.linalg.matrix_rank(design) == 3
    assert np.all((xi[:, 1] >= 0) & (xi[:, 1] < 1)) and np.all(
        xi[:, 0] >= s.latency.min() - TIME_EPS
    )
    assert len(np.unique(np.round(xi[:, 1], 6))) == 10  # 100 Hz ticks vs 30 Hz chunk steps
    j0, w = chunk_time_index(s.correction_time, s.query_time[s.selected_query], F_A)
    assert np.allclose(w, xi[:, 1]) and np.allclose(j0 + w, xi[:, 0] * F_A)
    feats = timing_features(torch.tensor([0.5, 0.5 + 1 / F_A]), torch.tensor([0.5, 0.5]), F_A)
    assert feats.dtype == torch.float32 and torch.allclose(
        feats, torch.tensor([[0.0, 0.0], [1 / F_A, 0.0]])
    )


def test_chunk_step_is_chunk_time_index_bit_for_bit():
    g = np.random.default_rng(0)
    t_k = np.round(g.uniform(0, 20, 4000) * F_A) / F_A + g.choice([0.0, 1e-7, -1e-7, 1e-3], 4000)
    t = (
        t_k
        + g.integers(0, 300, 4000) / 100
        + g.choice([0.0, 1e-7, -1e-7, 0.5 / F_A, -0.4 * TIME_EPS], 4000)
    )
    keep = t >= t_k - 0.9 * TIME_EPS  # at or after the query (within the tolerance)
    for a, b in zip(t[keep], t_k[keep], strict=True):
        assert chunk_step(a, b, F_A) == int(chunk_time_index(np.float64(a), np.float64(b), F_A)[0])
    with pytest.raises(ValueError, match="before its chunk"):
        chunk_step(0.0, 0.1, F_A)


def test_interpolate_chunk_at_one_time_is_interpolate_chunk_bit_for_bit():
    g = torch.Generator().manual_seed(0)
    chunk = torch.randn(10, 7, generator=g, dtype=torch.float64)
    t_k = 0.1 + 1e-9
    for t in [
        t_k,
        t_k + 1 / F_A,
        t_k + 2.5 / F_A,
        t_k + 0.0137,
        t_k + 9 / F_A,
        t_k + 11.3 / F_A,
        t_k - 0.5 * TIME_EPS,
        *(t_k + torch.rand(200, generator=g, dtype=torch.float64) * 0.5).tolist(),
    ]:
        expected = interpolate_chunk(chunk, t_k, torch.tensor([t], dtype=torch.float64), F_A)[0]
        assert interpolate_chunk_at(chunk, t_k, t, F_A).equal(expected)
    with pytest.raises(ValueError, match="float64 chunk"):
        interpolate_chunk_at(chunk.float(), t_k, t_k, F_A)


def test_interpolate_chunk_times_is_interpolate_chunk_bit_for_bit():
    g = torch.Generator().manual_seed(1)
    chunk = torch.randn(10, 7, generator=g, dtype=torch.float64)
    for t_k in (0.1 + 1e-9, 0.0, 3.4 - 1e-7):
        for start in (
            t_k,
            t_k - 0.5 * TIME_EPS,
            t_k + 0.0137,
            t_k + 8.7 / F_A,
            *(t_k + torch.rand(50, generator=g, dtype=torch.float64) * 0.4).tolist(),
        ):
            times = [start + j / F_A for j in range(5)]
            expected = interpolate_chunk(chunk, t_k, torch.tensor(times, dtype=torch.float64), F_A)
            assert interpolate_chunk_times(chunk, t_k, times, F_A).equal(expected)
    with pytest.raises(ValueError, match="float64 chunk"):
        interpolate_chunk_times(chunk.float(), 0.0, [0.0], F_A)


def test_timing_features_at_one_time_are_timing_features_bit_for_bit():
    g = np.random.default_rng(1)
    t_k = np.round(g.uniform(0, 20, 4000) * F_A) / F_A + g.choice([0.0, 1e-7, -1e-7, 1e-3], 4000)
    t = (
        t_k
        + g.integers(0, 300, 4000) / 100
        + g.choice([0.0, 1e-7, -1e-7, 0.5 / F_A, 2.5 / F_A, -0.4 * TIME_EPS], 4000)
    )
    for a, b in zip(t, t_k, strict=True):
        assert timing_features_at(a, b, F_A) == tuple(
            timing_features(np.float64(a), np.float64(b), F_A).tolist()
        )


def test_chunk_time_index_and_interpolation():
    j0, w = chunk_time_index(0.1 + 2.5 / F_A, 0.1, F_A)
    assert int(j0) == 2 and abs(float(w) - 0.5) < 1e-9
    j0, w = chunk_time_index(np.array([0.1, 0.1 + 3 / F_A, 5.0]), 0.1, F_A, horizon=10)
    assert j0.tolist() == [0, 3, 9] and w.tolist() == [
        0.0,
        0.0,
        0.0,
    ]  # exact steps; clamped at the end
    with pytest.raises(ValueError, match="before"):
        chunk_time_index(0.05, 0.1, F_A)

    g = torch.Generator().manual_seed(0)
    chunk = torch.randn(3, 8, 4, generator=g)
    t_k = torch.tensor([0.0, 1.0, 2.7], dtype=torch.float64)
    steps = t_k[:, None] + torch.arange(8, dtype=torch.float64)[None] / F_A
    # exact chunk steps: the chunk itself
    assert torch.equal(interpolate_chunk(chunk, t_k, steps, F_A), chunk)
    mid = interpolate_chunk(
        chunk, t_k, t_k[:, None] + torch.tensor([[0.5, 2.25]], dtype=torch.float64) / F_A, F_A
    )
    assert torch.allclose(mid[:, 0], 0.5 * (chunk[:, 0] + chunk[:, 1]))
    assert torch.allclose(mid[:, 1], 0.75 * chunk[:, 2] + 0.25 * chunk[:, 3])
    late = interpolate_chunk(
        chunk, t_k, t_k[:, None] + torch.tensor([[7.5, 20.0]], dtype=torch.float64) / F_A, F_A
    )
    assert torch.equal(late, chunk[:, [7, 7]])  # held at the last step past the chunk end
    # one chunk shared by several query times (broadcast leading dims), float32
    # times on a 100 Hz tick
    shared = interpolate_chunk(chunk[0], 0.0, torch.tensor([[0.01, 0.02]]), F_A)
    assert shared.shape == (1, 2, 4) and torch.allclose(
        shared[0, 0], 0.7 * chunk[0, 0] + 0.3 * chunk[0, 1]
    )


def test_config_validation_fails_fast():
    with pytest.raises(ValueError, match="period_max_s"):
        ScheduleConfig(period_min_s=0.5, period_max_s=0.2)
    with pytest.raises(ValueError, match="latency_mean_s"):
        ScheduleConfig(latency_mean_s=0.01)
    with pytest.raises(KeyError, match="latency_jiter_s"):
        ScheduleConfig.from_mapping({"latency_jiter_s": 0.1})
    assert ScheduleConfig.from_mapping({"serial": False, "period_min_s": 0.2}) == ScheduleConfig(
        serial=False, period_min_s=0.2
    )
    with pytest.raises(ValueError, match="increasing"):
        sample_schedule(FRAMES[::-1], END, CFG, seed=0)


# --- the widened latency distribution (schedule.latency_extra_max_s) ------------------------------

# sha256 over (query_time, ready_time, period, query_frame, noise_seed, correction_time,
# selected_query) of the schedule sampled before latency_extra_max_s existed: the default must
# reproduce it bit for bit.
GOLDEN = {
    7: (34, 978, "cab8502d42ca0f462bedf186ad484ad8e542cf8e17c61be5e315e26dfd66677c"),
    (0, 12): (33, 982, "fa19042a27798e5f5aced9d35879698f3a19bb3085f19af8faa4beb0223374de"),
}


def _fingerprint(sched: Schedule) -> tuple[int, int, str]:
    import hashlib

    d, h = sched.to_dict(), hashlib.sha256()
    for k in (
        "query_time",
        "ready_time",
        "period",
        "query_frame",
        "noise_seed",
        "correction_time",
        "selected_query",
    ):
        h.update(np.ascontiguousarray(d[k]).tobytes())
    return sched.n_queries, len(sched), h.hexdigest()


@pytest.mark.parametrize("seed", list(GOLDEN))
def test_the_default_schedule_is_bit_identical_to_the_schedule_before_latency_widening(seed):
    assert CFG.latency_extra_max_s == 0.0
    assert _fingerprint(sample_schedule(FRAMES, END, CFG, seed=seed)) == GOLDEN[seed]
    assert (
        _fingerprint(
            sample_schedule(FRAMES, END, ScheduleConfig(latency_extra_max_s=0.0), seed=seed)
        )
        == GOLDEN[seed]
    )


def test_a_widened_latency_covers_the_asked_range_and_keeps_the_noise():
    base = [sample_schedule(FRAMES, END, CFG, seed=s) for s in range(10)]
    wide = [
        sample_schedule(FRAMES, END, ScheduleConfig(latency_extra_max_s=0.2), seed=s)
        for s in range(10)
    ]
    extra = np.concatenate([w.latency for w in wide]) - CFG.latency_mean_s
    # base latency N(0.19, 0.02) plus U(0, 0.2): the added part spans the whole interval
    assert (
        extra.min() < 0.02 and extra.max() > 0.18 and extra.max() < 0.2 + 5 * CFG.latency_jitter_s
    )
    ages = np.concatenate([w.cache_age() for w in wide])
    base_max = max(b.cache_age().max() for b in base)
    # +200 ms deployment (L = 0.39 s) reaches 2 L = 0.78 s
    assert base_max < 0.7 and ages.max() > 0.79
    assert np.mean(ages > base_max) > 0.02
    for b, w in zip(
        base, wide, strict=True
    ):  # eps_k of query k does not depend on the timing distributions
        n = min(b.n_queries, w.n_queries)
        assert np.array_equal(b.noise_seed[:n], w.noise_seed[:n])
    with pytest.raises(ValueError, match="latency_extra_max_s"):
        ScheduleConfig(latency_extra_max_s=-0.1)


def test_a_schedule_saved_before_latency_widening_loads_with_the_default(tmp_path):
    d = sample_schedule(FRAMES, END, CFG, seed=7).to_dict()
    del d["config_latency_extra_max_s"]
    assert Schedule.from_dict(d).config == CFG
    with pytest.raises(KeyError, match="config_serial"):
        Schedule.from_dict({k: v for k, v in d.items() if k != "config_serial"})


def test_the_default_schedule_keys_the_same_targets_and_runs_as_before():
    from fdl import runs
    from fdl.config import compose
    from fdl.data.schedule import schedule_spec

    cfg = compose(["smoke"], [])
    before = {k: v for k, v in dict(cfg.schedule).items() if k != "latency_extra_max_s"}
    # the targets cache key of today's configs is unchanged
    assert schedule_spec(cfg.schedule) == before
    assert runs.run_name(cfg, "stage3") == "usb_insertion-default-smoke-full"
    wide = compose(["smoke"], ["schedule.latency_extra_max_s=0.2"])
    assert schedule_spec(wide.schedule)["latency_extra_max_s"] == 0.2
    assert runs.run_name(wide, "stage3") == "usb_insertion-default-smoke-full-extra200ms"
    assert runs.run_name(wide, "stage2") == runs.run_name(cfg, "stage2")  # the same teacher
    seeded = compose(["smoke"], ["schedule.latency_extra_max_s=0.2", "run.seed=1"])
    # a chain from stage 1
    assert runs.run_name(seeded, "stage1") == "usb_insertion-default-smoke-full-seed1"
    assert runs.run_name(seeded, "stage3") == "usb_insertion-default-smoke-full-extra200ms-seed1"
