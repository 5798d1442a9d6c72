"""The peak-force breakdown: each cause recognised on a hand-built trace with that
cause, and no other."""

import numpy as np

from fdl.analysis.peak_force import classify

N, DT = 300, 0.01


def _trace(force: np.ndarray, tcp_z: np.ndarray | None = None) -> dict:
    """A one-arm trace with the given true contact force (N,) along -z, the TCP at tcp_z
    (N,), command = TCP."""
    tcp = np.zeros((N, 1, 3))
    tcp[:, 0, 2] = np.linspace(0.1, 0.05, N) if tcp_z is None else tcp_z
    wrench = np.zeros((N, 1, 6))
    wrench[:, 0, 2] = force
    return {
        "time": np.arange(N) * DT,
        "true_wrench": wrench,
        "tcp_pos": tcp,
        "command_pos": tcp.copy(),
        "source": np.ones(N, int),
        "reference_id": np.repeat(np.arange(N // 20), 20),
        "correction_m": np.full((N, 1), np.nan),
    }


def _ramp(start: int, stop: int, peak: float) -> np.ndarray:
    force = np.zeros(N)
    force[start:stop] = np.linspace(0.0, peak, stop - start)
    force[stop:] = 0.0
    return force


def test_a_spike_out_of_free_space_is_an_impact():
    force = np.zeros(N)
    force[150:153] = [20.0, 55.0, 10.0]
    cause, facts = classify(_trace(force))
    assert cause == "impact"
    assert facts["peak_n"] == 55.0 and facts["peak_s"] == 1.51


def test_a_slow_build_up_under_a_low_command_is_pressing_and_its_spring_force_is_reported():
    trace = _trace(_ramp(100, 200, 30.0))
    trace["command_pos"][:, 0, 2] -= 0.03  # 3 cm below the TCP: 24 N at 800 N/m
    cause, facts = classify(trace)
    assert cause == "pressing"
    assert abs(facts["commanded_spring_n"] - 24.0) < 1e-9


def test_a_long_plateau_without_motion_is_a_jam():
    force = _ramp(50, 70, 20.0)
    force[70:200] = 20.0 + np.linspace(0, 1, 130)
    cause, facts = classify(_trace(force, tcp_z=np.full(N, 0.05)))
    assert cause == "jam"
    assert facts["above_half_peak_s"] >= 1.0


def test_a_command_jump_at_a_reference_switch_before_the_peak_is_named():
    trace = _trace(_ramp(100, 203, 30.0))
    trace["command_pos"][200:, 0, 2] -= (
        0.005  # 5 mm jump exactly where reference 10 takes over (tick 200)
    )
    assert classify(trace)[0] == "reference_switch"


def test_a_large_student_correction_at_the_peak_is_a_correction_push():
    trace = _trace(_ramp(100, 200, 30.0))
    trace["source"][:] = 2
    trace["correction_m"][:, 0] = 0.003
    cause, facts = classify(trace)
    assert cause == "correction_push" and abs(facts["correction_mm"] - 3.0) < 1e-9
    trace["correction_m"][:, 0] = 0.001  # a small correction does not explain the peak
    assert classify(trace)[0] == "pressing"


def test_the_approach_speed_is_the_tcp_speed_just_before_the_peak():
    tcp_z = np.full(N, 0.05)
    # descending at 20 mm/s until the hit at tick 150
    tcp_z[:151] = 0.05 + 0.02 * (150 - np.arange(151)) * DT
    force = np.zeros(N)
    force[150] = 30.0
    cause, facts = classify(_trace(force, tcp_z=tcp_z))
    assert cause == "impact" and abs(facts["approach_speed_m_s"] - 0.02) < 1e-9


def test_a_peak_on_the_tick_that_ended_the_episode_counts_though_the_trace_stops_before_it():
    trace = _trace(np.zeros(N))  # free space until the end of the trace
    assert classify(trace)[1]["peak_n"] == 0.0
    # the trial's peak: the damaging hit after the last row
    cause, facts = classify(trace, final_peak_n=84.0)
    assert cause == "impact" and facts["peak_n"] == 84.0 and abs(facts["peak_s"] - N * DT) < 1e-9
