"""The vehicle response model and its fit (mavswarm.vehicle_model)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import mavswarm.vehicle_model as vm
from mavswarm.vehicle_model import (
    STRUCTURES,
    VehicleModel,
    _grid,
    fit_response,
    normalized_rms_error,
    select_model,
    simulate_velocity,
    telemetry_noise_m_s,
)


def excite(model: VehicleModel, noise=0.02, seed=0, t_end=48.0, rate_hz=20.0, tele_hz=40.0):
    """Steps and reversals on both axes, telemetry sampled at tele_hz with white noise."""
    t = np.arange(0.0, t_end, 1.0 / rate_hz)
    c = np.zeros((t.size, 2))
    for t0, t1, ax, val in ((1, 4, 0, 1), (4, 7, 0, -1), (9, 12, 1, 1), (12, 15, 1, -1), (17, 22, 0, 4),
                            (22, 27, 0, -4), (30, 35, 1, 4), (35, 40, 1, -4), (42, 45, 0, 1.4), (42, 45, 1, 1.4)):
        c[(t >= t0) & (t < t1), ax] = val
    tg, cg = _grid(t, c, 0.002)
    v = simulate_velocity(model, tg, cg, np.zeros(2))
    tm = np.arange(0.01, t_end - 0.1, 1.0 / tele_hz)
    vm = np.stack([np.interp(tm, tg, v[:, j]) for j in (0, 1)], axis=1)
    vm = vm + np.random.default_rng(seed).normal(0.0, noise, vm.shape)
    return t, c, tm, vm


def test_first_order_step_with_delay_is_analytic():
    m = VehicleModel(lag_s=0.5, delay_s=0.2, gain=0.9)
    t = np.arange(0.0, 5.0, 0.001)
    c = (t >= 0.5).astype(float)[:, None]  # at rest, then a unit step at 0.5 s
    v = simulate_velocity(m, t, c, np.zeros(1))[:, 0]
    want = np.where(t > 0.7, 0.9 * (1.0 - np.exp(-(t - 0.7) / 0.5)), 0.0)
    assert np.abs(v - want).max() < 2e-3
    t50, t90 = m.step_times_s()
    assert t50 == pytest.approx(0.2 + 0.5 * math.log(2), abs=3e-3)
    assert t90 == pytest.approx(0.2 + 0.5 * math.log(10), abs=3e-3)


def test_acceleration_limit_is_a_ramp_on_the_horizontal_norm():
    m = VehicleModel(lag_s=0.3, accel_max_m_s2=1.5)
    t = np.arange(0.0, 3.0, 0.01)
    c = np.tile([3.0, 4.0], (t.size, 1))  # a 5 m/s diagonal step
    v = simulate_velocity(m, t, c, np.zeros(2))
    speed = np.hypot(v[:, 0], v[:, 1])
    assert speed[100] == pytest.approx(1.5, rel=1e-3)  # after 1 s at the limit
    np.testing.assert_allclose(v[100] / speed[100], [0.6, 0.8], rtol=1e-9)  # along the command
    # below the limit the nonlinear path is the linear one
    lin = simulate_velocity(VehicleModel(lag_s=0.3), t, c * 0.01, np.zeros(2))
    big = simulate_velocity(VehicleModel(lag_s=0.3, accel_max_m_s2=25.0), t, c * 0.01, np.zeros(2))
    np.testing.assert_allclose(lin, big, atol=1e-12)


def test_slow_part_is_two_parallel_lags():
    m = VehicleModel(lag_s=0.3, slow_fraction=0.25, slow_lag_s=4.0)
    t = np.arange(0.0, 20.0, 0.001)
    v = simulate_velocity(m, t, np.ones((t.size, 1)), np.zeros(1))[:, 0]  # a step at t = 0, no delay
    want = 0.75 * (1 - np.exp(-t / 0.3)) + 0.25 * (1 - np.exp(-t / 4.0))
    assert np.abs(v - want).max() < 1e-3
    g = m.frequency_response(np.array([0.0, 1.0]))
    assert g[0] == pytest.approx(1.0)
    a, b, c = m.state_space()
    s = 1j
    assert (c @ np.linalg.solve(s * np.eye(2) - a, b))[0, 0] == pytest.approx(g[1])


def test_fit_recovers_a_known_model_and_its_intervals_cover_it():
    truth = VehicleModel(lag_s=0.45, delay_s=0.12, gain=0.98, accel_max_m_s2=2.2)
    t, c, tm, vm = excite(truth)
    f = fit_response(t, c, tm, vm, "lag+accel", noise_m_s=0.02)
    for k in ("lag_s", "delay_s", "gain", "accel_max_m_s2"):
        got, want, ci = f.params[k], getattr(truth, k), f.ci95[k]
        assert abs(got - want) <= max(3 * ci, 1e-3), (k, got, want, ci)
        assert ci < 0.05 * max(want, 0.1)
    assert f.rms_residual_m_s == pytest.approx(0.02, rel=0.1)  # the noise, nothing more


def test_the_fit_runs_on_one_blas_thread(monkeypatch):
    """The fit's optimiser sees one BLAS thread even where the caller allows more: OpenBLAS's threads on the
    fit's tall, narrow Jacobian spin more than they compute (twice the CPU for no gain on 2 cores)."""
    import scipy.optimize
    from threadpoolctl import threadpool_info, threadpool_limits

    real = scipy.optimize.least_squares
    seen: list[list[int]] = []

    def spy(*a, **k):
        seen.append([i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"])
        return real(*a, **k)

    monkeypatch.setattr(scipy.optimize, "least_squares", spy)
    t, c, tm, v = excite(VehicleModel(lag_s=0.45, delay_s=0.12, accel_max_m_s2=2.2))
    with threadpool_limits(limits=2, user_api="blas"):  # what the caller allows (a 2-core machine's default)
        fit_response(t, c, tm, v, "lag+accel", noise_m_s=0.02)
        outside = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
    assert seen and all(n and set(n) == {1} for n in seen), seen
    assert outside and set(outside) == {2}  # the caller's setting is given back


def test_bic_picks_the_structure_that_made_the_data():
    px4_like = VehicleModel(lag_s=0.35, delay_s=0.05, gain=1.0, accel_max_m_s2=3.0, slow_fraction=0.15,
                            slow_lag_s=6.0)
    t, c, tm, vm = excite(px4_like, noise=0.03, seed=1)
    f = select_model(t, c, tm, vm)
    assert f.structure == "lag+accel+slow"
    assert f.params["slow_fraction"] == pytest.approx(0.15, abs=0.03)
    assert set(f.candidates) == set(STRUCTURES)
    copter_like = VehicleModel(lag_s=0.5, delay_s=0.1, accel_max_m_s2=2.0)
    t, c, tm, vm = excite(copter_like, noise=0.03, seed=2)
    f = select_model(t, c, tm, vm)
    assert f.structure == "lag+accel"  # a slow part would not pay for its two parameters


def test_telemetry_noise_estimate_ignores_the_steps():
    truth = VehicleModel(lag_s=0.45, accel_max_m_s2=2.2)
    _, _, _, vm = excite(truth, noise=0.05, seed=3)
    assert telemetry_noise_m_s(vm) == pytest.approx(0.05, rel=0.15)
    _, _, _, vm0 = excite(truth, noise=0.0)
    assert telemetry_noise_m_s(vm0) < 0.005


def test_normalized_rms_error():
    assert normalized_rms_error(np.zeros(4), np.full(4, 0.3), 3.0) == pytest.approx(0.1)


@pytest.mark.parametrize("kw, match", [
    ({"lag_s": 0.0}, "lag_s"), ({"lag_s": 0.5, "delay_s": -1}, "delay_s"), ({"lag_s": 0.5, "gain": 0}, "gain"),
    ({"lag_s": 0.5, "accel_max_m_s2": 0}, "accel_max"), ({"lag_s": 0.5, "slow_fraction": 1.0}, "slow_fraction"),
])
def test_bad_parameters_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        VehicleModel(**kw)


def test_unknown_structure():
    with pytest.raises(ValueError, match="structure must be one of"):
        fit_response(np.arange(3.0), np.zeros((3, 2)), np.arange(3.0), np.zeros((3, 2)), "cubic")


def _stepwise(model, t, c, v0):
    """The acceleration-limited recursion one step at a time, as simulate_velocity's docstring states it."""
    import math

    dt = t[1] - t[0]
    cd = vm._delayed(c, model.delay_s / dt) * model.gain
    f, lim = model.slow_fraction, model.accel_max_m_s2 * dt
    a1, a2 = 1 - math.exp(-dt / model.lag_s), 1 - math.exp(-dt / model.slow_lag_s)
    x1, x2 = (1 - f) * np.asarray(v0, float), f * np.asarray(v0, float)
    out = np.empty_like(cd)
    for i in range(len(t)):
        out[i] = x1 + x2
        d1, d2 = a1 * ((1 - f) * cd[i] - x1), a2 * (f * cd[i] - x2)
        h = np.linalg.norm(d1 + d2)
        s = lim / h if h > lim else 1.0
        x1, x2 = x1 + s * d1, x2 + s * d2
    return out


@pytest.mark.parametrize("axes", [1, 2, 3])  # two axes (north, east) take an unrolled path of their own
def test_the_limited_response_in_linear_stretches_is_the_stepwise_recursion(axes):
    rng = np.random.default_rng(7)
    t = np.arange(0.0, 40.0, 0.01)
    steps = np.repeat(rng.uniform(-6, 6, size=(20, axes)), len(t) // 20 + 1, axis=0)[: len(t)]
    for model in (vm.VehicleModel(lag_s=0.5, delay_s=0.29, gain=1.02, accel_max_m_s2=2.47),
                  vm.VehicleModel(lag_s=0.35, delay_s=0.22, gain=0.96, accel_max_m_s2=1.2, slow_fraction=0.3,
                                  slow_lag_s=5.9),
                  # the limit binds only just after the largest steps: long linear stretches, filtered in windows
                  # that double across them
                  vm.VehicleModel(lag_s=0.8, delay_s=0.1, accel_max_m_s2=7.0, slow_fraction=0.1, slow_lag_s=3.0)):
        got = vm.simulate_velocity(model, t, steps, np.zeros(axes))
        ref = _stepwise(model, t, steps, np.zeros(axes))
        assert np.abs(got - ref).max() < 1e-9
