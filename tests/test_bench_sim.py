"""`fdl bench sim`: every task reported, the single-arm and the bimanual means apart."""

import pytest

from fdl.bench import sim as bench_sim


@pytest.mark.sim
def test_bench_reports_single_arm_and_bimanual_means_apart():
    result = bench_sim.measure(episodes=1, tasks=["usb_insertion", "plug_insertion"])
    assert (
        result["per_task"]["usb_insertion"]["arms"] == 1
        and result["per_task"]["plug_insertion"]["arms"] == 2
    )
    per = result["per_task"]
    assert result["realtime_factor_control"] == per["usb_insertion"]["control"]["cpu"]
    assert result["realtime_factor_collect"] == per["usb_insertion"]["collect"]["cpu"]
    assert result["realtime_factor_control_bimanual"] == per["plug_insertion"]["control"]["cpu"]
    assert result["realtime_factor_collect_bimanual"] == per["plug_insertion"]["collect"]["cpu"]
    assert (
        result["realtime_factor_control_unguarded"]
        == per["usb_insertion"]["control_unguarded"]["cpu"]
    )
    assert (
        result["realtime_factor_control_bimanual_unguarded"]
        == per["plug_insertion"]["control_unguarded"]["cpu"]
    )
    assert all(
        result[k] > 0
        for k in ("realtime_factor_control_bimanual_wall", "realtime_factor_collect_bimanual_wall")
    )
