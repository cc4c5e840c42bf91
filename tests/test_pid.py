"""The demo's PID baseline: gravity preload, a hand-computed step, config, a toy plant."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from hil.controllers import (
    ControllerConfigError,
    Desired,
    Exchange,
    LegUnit,
    Measurement,
    make_leg_units,
)
from hil.controllers.pid import KD_DEMO, KD_PAPER_TABLE1, PidConfig, PidUnit, config_from_params
from hil.platform.params import PlatformParams

DT = 0.001
# (m_lower + m_upper + 1.3 m_platform / 6) g = (92.11 + 51.81 + 1.3 * 1216.9 / 6) * 9.81
#   = (143.92 + 263.661667) * 9.81 = 407.581667 * 9.81 = 3998.376150 N
PRELOAD_N = (92.11 + 51.81 + 1.3 * 1216.9 / 6.0) * 9.81


def test_preload_value_by_hand() -> None:
    assert pytest.approx(3998.376150, abs=1e-6) == PRELOAD_N
    assert PidConfig().preload_n == pytest.approx(PRELOAD_N, rel=1e-15)


def test_preload_holds_gravity_at_t0() -> None:
    """e = 0 and q_dot = 0 at t = 0: F is exactly the preload, whatever the neighbours say."""
    unit = make_leg_units("pid", {})[0]
    ex = unit.prepare(0.0, Measurement(3.4, 0.0), Desired(3.4, 0.0, 0.0))
    assert ex == Exchange(0.0, 0.0)
    assert unit.update(Exchange(0.3, 1.0), Exchange(-0.2, 5.0)) == pytest.approx(
        PRELOAD_N, rel=1e-14
    )


@pytest.mark.parametrize("kd", [KD_DEMO, KD_PAPER_TABLE1])
def test_hand_computed_step(kd: float) -> None:
    """q^d = 3.5, q = 3.49 (e = 0.01), q_dot = 0.02, held for two cycles."""
    unit = make_leg_units("pid", {"Kd": kd}, period_s=DT)[1]
    meas, desired = Measurement(3.49, 0.02), Desired(3.5, 0.03, 0.0)
    ex = unit.prepare(0.0, meas, desired)
    assert ex.c_dq == pytest.approx(0.01, rel=1e-12)  # c = 1
    assert ex.c_dq_dot == pytest.approx(0.01, rel=1e-12)  # 0.03 - 0.02
    # F = 2e6 * 0.01 + preload - Kd * 0.02
    assert unit.update(Exchange(0, 0), Exchange(0, 0)) == pytest.approx(
        20000.0 + PRELOAD_N - kd * 0.02, rel=1e-12
    )
    # integral += 0.001 * 0.01 -> Ki * 1e-5 = 0.1 N more
    unit.prepare(0.001, meas, desired)
    assert unit.update(Exchange(0, 0), Exchange(0, 0)) == pytest.approx(
        20000.0 + PRELOAD_N + 0.1 - kd * 0.02, rel=1e-12
    )
    assert unit.state()["integral_force_n"] == pytest.approx(PRELOAD_N + 0.2, rel=1e-12)


def test_gains_and_kd_choices() -> None:
    cfg = PidConfig()
    assert (cfg.Kp, cfg.Ki, cfg.Kd) == (2e6, 1e4, 4.5e4)
    assert KD_PAPER_TABLE1 == 4500.0
    unit = make_leg_units("pid", {"Kd": KD_PAPER_TABLE1})[0]
    assert isinstance(unit, PidUnit)


def test_config_from_params_matches_defaults(params: PlatformParams) -> None:
    cfg = make_leg_units("pid", config_from_params(params))
    unit = cfg[0]
    unit.prepare(0.0, Measurement(3.4, 0.0), Desired(3.4, 0.0, 0.0))
    assert unit.update(Exchange(0, 0), Exchange(0, 0)) == pytest.approx(PRELOAD_N, rel=1e-12)


@pytest.mark.parametrize(
    ("config", "match"),
    [
        ({"kp": 1.0}, r"'kp': value 1.0 is not a known key \(allowed: Kp, Ki, Kd"),
        ({"Kp": -2e6}, r"'Kp': value -2000000.0 is at or below the limit 0"),
        ({"Ki": 0.0}, r"'Ki': value 0.0 is at or below the limit 0"),
        ({"platform_mass_kg": -1}, r"'platform_mass_kg': value -1 is below the limit 0"),
    ],
)
def test_config_refused(config: dict[str, object], match: str) -> None:
    with pytest.raises(ControllerConfigError, match=match):
        make_leg_units("pid", config)


# --- a decoupled toy plant ------------------------------------------------------------------------
def _desired(i: int, t: float) -> Desired:
    w = t + i
    return Desired(3.5 + 0.1 * i + 0.05 * math.sin(w), 0.05 * math.cos(w), -0.05 * math.sin(w))


def simulate(units: list[LegUnit], mass_kg: float = 400.0, gravity_n: float = 4000.0) -> dict:
    """Six independent masses M q_ddot + G = tau_i (no CAN), 10 substeps per period."""
    q = [_desired(i, 0.0).q_m - 0.02 * (1 + 0.2 * i) for i in range(6)]
    v = [_desired(i, 0.0).q_dot_m_s for i in range(6)]
    out = {}
    for k in range(2001):
        t = k * DT
        des = [_desired(i, t) for i in range(6)]
        if k in (0, 2000):
            out[round(t, 3)] = np.array([des[i].q_m - q[i] for i in range(6)])
        ex = [u.prepare(t, Measurement(q[i], v[i]), des[i]) for i, u in enumerate(units)]
        force = [u.update(ex[i - 1], ex[(i + 1) % 6]) for i, u in enumerate(units)]
        for _ in range(10):
            for i in range(6):
                v[i] += DT / 10 * (force[i] - gravity_n) / mass_kg
                q[i] += DT / 10 * v[i]
    return out


def test_toy_plant_converges_to_derivative_lag() -> None:
    """The error decays from its initial value to the steady lag of derivative-on-measurement:
    Kp e = Kd q_dot (+ M q_ddot^d + the small gravity residual), e ~ Kd q_dot^d / Kp ~ 1 mm.
    """
    dq = simulate(make_leg_units("pid", {}, period_s=DT))
    assert np.max(np.abs(dq[2.0])) < 0.1 * np.max(np.abs(dq[0.0]))
    lag = [
        (KD_DEMO * _desired(i, 2.0).q_dot_m_s + 400.0 * _desired(i, 2.0).q_ddot_m_s2) / 2e6
        for i in range(6)
    ]
    np.testing.assert_allclose(dq[2.0], lag, rtol=0.05, atol=2e-5)


def test_cycle_time_six_units() -> None:
    """Measured, printed (not asserted)."""
    units = make_leg_units("pid", {}, period_s=DT)
    meas, des = Measurement(3.5, 0.01), Desired(3.5, 0.02, 0.1)
    n = 5000
    start = time.perf_counter()
    for k in range(n):
        ex = [u.prepare(k * DT, meas, des) for u in units]
        for i, u in enumerate(units):
            u.update(ex[i - 1], ex[(i + 1) % 6])
    print(f"pid: {(time.perf_counter() - start) / n * 1e6:.1f} us per cycle for six units")
