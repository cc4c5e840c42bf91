"""The fully adaptive synchronized law against hand-worked cycles, invariants and a toy plant."""

from __future__ import annotations

import gc
import math
import time
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.controllers import (
    ControllerConfigError,
    ControllerInputError,
    ControllerStateError,
    Desired,
    Exchange,
    LegUnit,
    Measurement,
    controller_names,
    make_leg_units,
)
from hil.controllers.fafs import FafsConfig, FafsUnit, q0_from_params
from hil.node.joint_trajectory import JointTrajectory
from hil.node.trajectory import paper_trajectory
from hil.platform.kinematics import Kinematics
from hil.platform.params import PlatformParams

DT = 0.001


def one_unit(**config: object) -> LegUnit:
    return make_leg_units("fafs", config, leg_count=6, period_s=DT)[2]


# --- hand-worked cycles -------------------------------------------------------------------------
def test_hand_worked_cycles_unity_coupling() -> None:
    """Two cycles of leg i with c = 1, Table 1 gains, dt = 1 ms, worked out by hand."""
    unit = one_unit()
    desired = Desired(3.5, 0.2, 0.5)  # q^d, q_dot^d, q_ddot^d
    meas = Measurement(3.49, 0.1)  # q, q_dot
    prev = Exchange(0.02, 0.05)  # leg i-1: c dq, d/dt(c dq)
    nxt = Exchange(0.005, -0.05)  # leg i+1

    # Cycle 1. dq = 3.5 - 3.49 = 0.01, dq_dot = 0.2 - 0.1 = 0.1 -> exchange (0.01, 0.1).
    ex = unit.prepare(0.0, meas, desired)
    assert ex.c_dq == pytest.approx(0.01, rel=1e-12)
    assert ex.c_dq_dot == pytest.approx(0.1, rel=1e-12)
    force = unit.update(prev, nxt)
    # eps_i = 0.01 - 0.005 = 0.005; eps_{i-1} = 0.02 - 0.01 = 0.01; difference -0.005.
    # eps_dot_i = 0.1 - (-0.05) = 0.15; eps_dot_{i-1} = 0.05 - 0.1 = -0.05; difference 0.2.
    # e = 0.01 + 10 * 0 = 0.01; e_dot = 0.1 + 10 * (-0.005) = 0.05
    # u = 0.2 + 0 + 10 * (-0.005) + 10 * 0.01 = 0.25; r = 0.25 - 0.1 = 0.15 (= 0.05 + 10 * 0.01)
    # u_dot = 0 + 0.5 + 0 + 0 + 10 * 0.2 + 10 * 0.05 = 3.0
    # K^N = 0.8 * 3.0 + 0.8 * 0.25 + 200 = 202.6
    # tau = 1 * 3.0 + 1 * 0.25 + 300 + 202.6 + 50000 * 0.15 + 50000 * (-0.005) = 7755.85
    s = unit.state()
    for key, value in {
        "eps": 0.005,
        "eps_prev": 0.01,
        "e": 0.01,
        "e_dot": 0.05,
        "u": 0.25,
        "r": 0.15,
        "u_dot": 3.0,
        "K_N_hat": 202.6,
        "tau_n": 7755.85,
    }.items():
        assert s[key] == pytest.approx(value, rel=1e-12), key
    assert force == pytest.approx(7755.85, rel=1e-12)
    # Forward Euler, dt = 0.001:
    # integral = 0 + 0.001 * (-0.005) = -5e-6
    # K_r = 50000 + 0.001 * 200000 * 0.15^2 = 50004.5
    # D^M = 0.8 + 0.001 * 1 * 0.15 * 3.0 = 0.80045
    # D^C = 0.8 + 0.001 * 1 * 0.15 * 0.25 = 0.8000375
    # D^G = 200 + 0.001 * 1 * 0.15 = 200.00015
    for key, value in {
        "integral": -5e-6,
        "K_r_hat": 50004.5,
        "D_M_hat": 0.80045,
        "D_C_hat": 0.8000375,
        "D_G_hat": 200.00015,
    }.items():
        assert s[key] == pytest.approx(value, rel=1e-12), key

    # Cycle 2, same inputs: only the integral and the estimates moved.
    unit.prepare(0.001, meas, desired)
    force = unit.update(prev, nxt)
    # e = 0.01 + 10 * (-5e-6) = 0.00995; e_dot = 0.05 (unchanged)
    # u = 0.2 - 0.05 + 10 * 0.00995 = 0.2495; r = 0.2495 - 0.1 = 0.1495; u_dot = 3.0
    # K^N = 0.80045 * 3.0 + 0.8000375 * 0.2495 + 200.00015
    k_n = 0.80045 * 3.0 + 0.8000375 * 0.2495 + 200.00015
    # tau = 3.0 + 0.2495 + 300 + K^N + 50004.5 * 0.1495 - 250
    tau = 3.0 + 0.2495 + 300.0 + k_n + 50004.5 * 0.1495 - 250.0
    s = unit.state()
    assert s["e"] == pytest.approx(0.00995, rel=1e-12)
    assert s["r"] == pytest.approx(0.1495, rel=1e-12)
    assert s["K_N_hat"] == pytest.approx(k_n, rel=1e-12)
    assert force == pytest.approx(tau, rel=1e-12)
    assert s["K_r_hat"] == pytest.approx(50004.5 + 0.001 * 200000 * 0.1495**2, rel=1e-12)
    assert s["integral"] == pytest.approx(-1e-5, rel=1e-12)


def test_hand_worked_cycle_normalized_coupling() -> None:
    """c = q0 / q^d with q0 = 3, q^d = 3.75: one cycle by hand, neighbours synchronized."""
    unit = one_unit(coupling="normalized", q0_m=3.0)
    ex = unit.prepare(0.0, Measurement(3.7, 0.25), Desired(3.75, 0.3, 0.1))
    # c = 3 / 3.75 = 0.8; c_dot = -3 * 0.3 / 3.75^2 = -0.064
    # c_ddot = -3 * 0.1 / 3.75^2 + 2 * 3 * 0.3^2 / 3.75^3 = -0.0213333.. + 0.01024
    c, c_dot = 0.8, -0.064
    c_ddot = -3.0 * 0.1 / 3.75**2 + 2.0 * 3.0 * 0.09 / 3.75**3
    # dq = 0.05, dq_dot = 0.05; c dq = 0.04; d/dt(c dq) = -0.064 * 0.05 + 0.8 * 0.05 = 0.0368
    assert ex.c_dq == pytest.approx(0.04, rel=1e-12)
    assert ex.c_dq_dot == pytest.approx(0.0368, rel=1e-12)
    force = unit.update(Exchange(0.04, 0.0368), Exchange(0.04, 0.0368))  # eps_i = eps_{i-1} = 0
    # e = 0.04; e_dot = 0.0368; u = 0.8 * 0.3 - 0.064 * 0.05 + 10 * 0.04 = 0.6368
    # r = 0.6368 - 0.8 * 0.25 = 0.4368
    # u_dot = c_dot*0.3 + c*0.1 + c_ddot*0.05 + c_dot*0.05 + 10 * 0.0368
    u, r = 0.6368, 0.4368
    u_dot = c_dot * 0.3 + c * 0.1 + c_ddot * 0.05 + c_dot * 0.05 + 10.0 * 0.0368
    a = (u_dot - c_dot * 0.25) / c  # c^-1 (u_dot - c_dot q_dot)
    k_n = 0.8 * abs(a) + 0.8 * abs(u / c) + 200.0
    tau = a + u / c + 300.0 + k_n + 50000.0 * r / c  # + c K_eps * 0
    s = unit.state()
    assert (s["c"], s["c_dot"], s["c_ddot"]) == pytest.approx((c, c_dot, c_ddot), rel=1e-12)
    assert s["u"] == pytest.approx(u, rel=1e-12)
    assert s["r"] == pytest.approx(r, rel=1e-12)
    assert s["u_dot"] == pytest.approx(u_dot, rel=1e-12)
    assert force == pytest.approx(tau, rel=1e-12)
    # Units of c^-1 r are m/s: K_r grows by dt k_r (r / c)^2.
    assert s["K_r_hat"] == pytest.approx(50000.0 + 0.001 * 200000.0 * (r / c) ** 2, rel=1e-12)


def test_pure_feedforward_when_on_track_and_sign_of_zero() -> None:
    """On the trajectory with synchronized neighbours r = 0 exactly: sign(0) = 0, no K^N term."""
    unit = one_unit()
    unit.prepare(0.0, Measurement(3.5, 0.2), Desired(3.5, 0.2, 0.5))
    force = unit.update(Exchange(0.0, 0.0), Exchange(0.0, 0.0))
    # u = q_dot^d = 0.2, u_dot = q_ddot^d = 0.5: tau = K^M 0.5 + K^C 0.2 + K^G = 300.7
    assert unit.state()["r"] == 0.0
    assert force == pytest.approx(300.7, rel=1e-12)


def test_boundary_layer_against_sign() -> None:
    """The hand cycle above (c^-1 r = 0.15 m/s, K^N = 202.6) with sign_mode = "sat"."""
    args = (Measurement(3.49, 0.1), Desired(3.5, 0.2, 0.5))
    nb = (Exchange(0.02, 0.05), Exchange(0.005, -0.05))
    forces = {}
    for name, cfg in {
        "sign": {},
        "wide": {"sign_mode": "sat", "boundary_layer_m_s": 0.3},
        "narrow": {"sign_mode": "sat", "boundary_layer_m_s": 0.1},
    }.items():
        unit = one_unit(**cfg)
        unit.prepare(0.0, *args)
        forces[name] = unit.update(*nb)
    # width 0.3: sat(0.15 / 0.3) = 0.5 -> tau = 7755.85 - 0.5 * 202.6 = 7654.55
    assert forces["sign"] == pytest.approx(7755.85, rel=1e-12)
    assert forces["wide"] == pytest.approx(7654.55, rel=1e-12)
    # width 0.1: 0.15 / 0.1 > 1 saturates, same as sign()
    assert forces["narrow"] == pytest.approx(7755.85, rel=1e-12)


# --- sign convention and invariants -----------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(
    qd=st.floats(3.0, 4.5),
    qd_dot=st.floats(-0.5, 0.5),
    q_dot=st.floats(-0.5, 0.5),
    lag=st.floats(1e-4, 0.05),
    neighbour=st.floats(-0.05, 0.05),
    coupling=st.sampled_from(["unity", "normalized"]),
)
def test_lagging_leg_gets_more_extension_force(
    qd: float, qd_dot: float, q_dot: float, lag: float, neighbour: float, coupling: str
) -> None:
    """tau = M q_ddot + ..., dq = q^d - q: a leg further behind (q smaller) gets a larger tau."""
    cfg = {"coupling": coupling, "q0_m": 3.2}
    nb = Exchange(neighbour, 0.0)
    forces = []
    for q in (qd + lag, qd, qd - lag):  # ahead, on track, behind
        unit = one_unit(**cfg)
        unit.prepare(0.0, Measurement(q, q_dot), Desired(qd, qd_dot, 0.0))
        forces.append(unit.update(nb, nb))
    assert forces[0] < forces[1] < forces[2]


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(-0.05, 0.05), st.floats(-0.5, 0.5), st.floats(-0.05, 0.05), st.floats(-1, 1)
        ),
        min_size=1,
        max_size=30,
    ),
    st.sampled_from(["unity", "normalized"]),
    st.sampled_from(["sign", "sat"]),
)
def test_adaptive_estimates_never_decrease(
    cycles: list[tuple[float, float, float, float]], coupling: str, sign_mode: str
) -> None:
    """(22): every estimate's rate is a product of absolute values, so it only grows."""
    unit = one_unit(coupling=coupling, q0_m=3.2, sign_mode=sign_mode)
    keys = ("K_r_hat", "D_M_hat", "D_C_hat", "D_G_hat")
    before = [unit.state()[k] for k in keys]
    assert before == [50000.0, 0.8, 0.8, 200.0]  # Table 1 initial values
    for k, (dq, dq_dot, neighbour, qdd) in enumerate(cycles):
        unit.prepare(k * DT, Measurement(3.5 - dq, 0.1 - dq_dot), Desired(3.5, 0.1, qdd))
        unit.update(Exchange(neighbour, 0.0), Exchange(-neighbour, 0.0))
        s = unit.state()
        after = [s[key] for key in keys]
        assert all(a >= b for a, b in zip(after, before, strict=True))
        if abs(s["r"]) > 1e-3:  # a growth representable next to K_r ~ 5e4
            assert after[0] > before[0] and after[3] > before[3]
        before = after


def test_normalized_coupling_satisfies_synchronization_function(kin: Kinematics) -> None:
    """c_i q_i^d = q0 for all legs (7); c_dot, c_ddot against finite differences of c(t)."""
    q0 = 3.15
    joint = JointTrajectory(paper_trajectory(), kin)
    config = FafsConfig(coupling="normalized", q0_m=q0)

    def c_of(t: float) -> np.ndarray:
        """(c, c_dot, c_ddot) per leg from fresh units given q^d(t) (state after prepare)."""
        qd, qd_dot, qd_ddot = joint.sample(t)
        out = []
        for i in range(6):
            unit = FafsUnit(config, i, 6, DT)
            unit.prepare(t, Measurement(qd[i], qd_dot[i]), Desired(qd[i], qd_dot[i], qd_ddot[i]))
            s = unit.state()
            out.append((s["c"], s["c_dot"], s["c_ddot"]))
        return np.array(out)

    h = 1e-4
    for t in (0.3, 1.5, 2.5, 3.7, 4.4):  # away from the corners
        qd = joint.sample(t)[0]
        c = c_of(t)
        np.testing.assert_allclose(c[:, 0] * qd, q0, rtol=1e-14)
        cp, cm = c_of(t + h)[:, 0], c_of(t - h)[:, 0]
        np.testing.assert_allclose(c[:, 1], (cp - cm) / (2 * h), rtol=0, atol=1e-8)
        np.testing.assert_allclose(c[:, 2], (cp - 2 * c[:, 0] + cm) / h**2, rtol=0, atol=1e-5)
        assert np.any(np.abs(c[:, 2]) > 1e-4)  # a real check, not 0 == 0


def test_q0_from_params_is_mean_home_length(params: PlatformParams) -> None:
    assert q0_from_params(params) == pytest.approx(3.15380068, abs=1e-8)


# --- isolation ------------------------------------------------------------------------------------
_ATOMS = (
    int,
    float,
    str,
    bytes,
    bool,
    type(None),
    type,
    types.ModuleType,
    types.FunctionType,
    types.BuiltinFunctionType,
)


def _mutable_reachable(obj: object) -> dict[int, object]:
    """Every non-atomic object reachable from ``obj`` (types and modules not followed)."""
    seen: dict[int, object] = {}
    stack = [obj]
    while stack:
        for ref in gc.get_referents(stack.pop()):
            if isinstance(ref, _ATOMS) or id(ref) in seen:
                continue
            if not isinstance(ref, tuple):
                seen[id(ref)] = ref
            stack.append(ref)
    return seen


class _Holder:
    __slots__ = ("box",)

    def __init__(self, box: list[float]) -> None:
        self.box = box


def test_reachability_walk_detects_sharing() -> None:
    """Positive control for the isolation test: a shared container is found."""
    shared: list[float] = [0.0]
    a, b = _Holder(shared), _Holder(shared)
    assert _mutable_reachable(a).keys() & _mutable_reachable(b).keys() == {id(shared)}
    assert not _mutable_reachable(_Holder([0.0])).keys() & _mutable_reachable(a).keys()


def _script(k: int, i: int, perturb: float) -> tuple[Measurement, Desired, Exchange, Exchange]:
    w = 0.1 * k + i
    return (
        Measurement(3.5 + 0.01 * math.sin(w) + perturb, 0.02 * math.cos(w)),
        Desired(3.5 + 0.001 * i, 0.01, 0.001 * i),
        Exchange(0.001 * math.sin(w + 1.0), 0.002 * math.cos(w)),
        Exchange(0.001 * math.cos(w + 2.0), -0.002 * math.sin(w)),
    )


def _scripted_run(name: str, config: dict[str, object], perturbed_leg: int | None) -> list:
    units = make_leg_units(name, config, period_s=DT)
    log = []
    for k in range(50):
        row = []
        for i, unit in enumerate(units):
            perturb = 1e-3 if (i == perturbed_leg and k >= 10) else 0.0
            meas, desired, prev, nxt = _script(k, i, perturb)
            ex = unit.prepare(k * DT, meas, desired)
            row.append((ex, unit.update(prev, nxt), unit.state()))
        log.append(row)
    return log


@pytest.mark.parametrize(
    ("name", "config"),
    [
        ("fafs", {}),
        ("fafs", {"coupling": "normalized", "q0_m": 3.2, "sign_mode": "sat"}),
        ("pid", {}),
    ],
)
def test_units_are_isolated(name: str, config: dict[str, object]) -> None:
    units = make_leg_units(name, config, period_s=DT)
    reach = [_mutable_reachable(u) for u in units]
    for i in range(6):
        for j in range(i + 1, 6):
            assert not reach[i].keys() & reach[j].keys(), (i, j)
    for cls in type(units[0]).__mro__:
        for attr, value in vars(cls).items():
            if not attr.startswith("_"):
                assert not isinstance(value, list | dict | set | bytearray), (cls, attr)

    reference = _scripted_run(name, config, None)
    perturbed = _scripted_run(name, config, 3)
    for ref_row, per_row in zip(reference, perturbed, strict=True):
        for i in range(6):
            if i != 3:
                assert ref_row[i] == per_row[i]  # bit-identical exchange, force and state
    assert reference[-1][3][1] != perturbed[-1][3][1]


# --- call order, input checks, config ------------------------------------------------------------
def test_call_order_and_input_checks() -> None:
    unit = one_unit()
    with pytest.raises(ControllerStateError, match="without a pending prepare"):
        unit.update(Exchange(0.0, 0.0), Exchange(0.0, 0.0))
    with pytest.raises(ControllerInputError, match="q_dot_m_s = nan"):
        unit.prepare(0.0, Measurement(3.5, math.nan), Desired(3.5, 0.0, 0.0))
    with pytest.raises(ControllerInputError, match="must be"):
        unit.prepare(0.0, Measurement(3.5, "fast"), Desired(3.5, 0.0, 0.0))  # type: ignore[arg-type]
    with pytest.raises(ControllerInputError, match="must be > 0"):
        unit.prepare(0.0, Measurement(3.5, 0.0), Desired(0.0, 0.0, 0.0))
    unit.prepare(0.0, Measurement(3.5, 0.0), Desired(3.5, 0.0, 0.0))
    with pytest.raises(ControllerInputError, match="next_c_dq = inf"):
        unit.update(Exchange(0.0, 0.0), Exchange(math.inf, 0.0))
    unit.prepare(0.0, Measurement(3.5, 0.0), Desired(3.5, 0.0, 0.0))  # abandons, re-prepares
    unit.update(Exchange(0.0, 0.0), Exchange(0.0, 0.0))
    with pytest.raises(ControllerStateError, match="does not advance"):
        unit.prepare(0.0, Measurement(3.5, 0.0), Desired(3.5, 0.0, 0.0))
    assert unit.state()["t_s"] == 0.0


def test_defaults_are_table_1() -> None:
    cfg = FafsConfig()
    assert (cfg.mu, cfg.Lambda, cfg.K_M, cfg.K_C, cfg.K_G) == (10, 10, 1, 1, 300)
    assert (cfg.d_M, cfg.d_C, cfg.d_G, cfg.D_M_0, cfg.D_C_0, cfg.D_G_0) == (1, 1, 1, 0.8, 0.8, 200)
    assert (cfg.k_r, cfg.K_r_0, cfg.K_eps) == (200000, 50000, 50000)
    assert (cfg.coupling, cfg.sign_mode) == ("unity", "sign")


@pytest.mark.parametrize(
    ("config", "match"),
    [
        ({"mu2": 1.0}, r"'mu2': value 1.0 is not a known key \(allowed: mu, Lambda"),
        ({"K_eps": 0}, r"'K_eps': value 0 is at or below the limit 0 \(must be > 0\)"),
        ({"k_r": -5.0}, r"'k_r': value -5.0 is at or below the limit 0"),
        ({"Lambda": math.nan}, r"'Lambda': value nan must be finite"),
        ({"mu": "10"}, r"'mu': value '10' must be a number"),
        ({"mu": True}, r"'mu': value True must be a number"),
        ({"coupling": "ring"}, r"'coupling': value 'ring' is not one of \('unity', 'normalized'\)"),
        ({"coupling": "normalized"}, r"'q0_m': value None; required"),
        ({"q0_m": -3.0}, r"'q0_m': value -3.0 is at or below the limit 0"),
    ],
)
def test_config_refused(config: dict[str, object], match: str) -> None:
    with pytest.raises(ControllerConfigError, match=match):
        make_leg_units("fafs", config)


def test_registry() -> None:
    assert {"fafs", "as", "ccc", "pid"} <= set(controller_names())
    with pytest.raises(ControllerConfigError, match="'lqr' is not known"):
        make_leg_units("lqr", {})
    with pytest.raises(ControllerConfigError, match="leg_count"):
        make_leg_units("fafs", {}, leg_count=0)
    with pytest.raises(ControllerConfigError, match="period_s"):
        make_leg_units("fafs", {}, period_s=0.0)
    units = make_leg_units("fafs", {"mu": 5}, leg_count=3, period_s=0.002)
    assert [u.leg_index for u in units] == [0, 1, 2]
    assert all(isinstance(u, FafsUnit) and u.period_s == 0.002 for u in units)


# --- a decoupled toy plant ------------------------------------------------------------------------
def _desired(i: int, t: float) -> Desired:
    """Smooth per-leg trajectory (not the paper's: bounded q_ddot^d everywhere)."""
    w = t + i
    return Desired(3.5 + 0.1 * i + 0.05 * math.sin(w), 0.05 * math.cos(w), -0.05 * math.sin(w))


def simulate(
    units: list[LegUnit], gravity_n: list[float], mass_kg: float = 400.0, end_s: float = 2.0
) -> dict[float, np.ndarray]:
    """Six independent masses M q_ddot + G_i = tau_i, exchanges passed directly (no CAN).

    Force held over the period, 10 semi-implicit Euler substeps. Returns dq at a few times.
    """
    q = [_desired(i, 0.0).q_m - 0.02 * (1 + 0.2 * i) for i in range(6)]
    v = [_desired(i, 0.0).q_dot_m_s for i in range(6)]
    out = {}
    for k in range(round(end_s / DT) + 1):
        t = k * DT
        des = [_desired(i, t) for i in range(6)]
        if k in (0, 200, 2000):
            out[round(t, 3)] = np.array([des[i].q_m - q[i] for i in range(6)])
        ex = [u.prepare(t, Measurement(q[i], v[i]), des[i]) for i, u in enumerate(units)]
        force = [u.update(ex[i - 1], ex[(i + 1) % 6]) for i, u in enumerate(units)]
        h = DT / 10
        for _ in range(10):
            for i in range(6):
                v[i] += h * (force[i] - gravity_n[i]) / mass_kg
                q[i] += h * v[i]
    return out


def test_toy_plant_converges_when_condition_20_holds() -> None:
    """With |K^G - G| <= D^G(0) (condition (20) met from the start) dq -> 0."""
    units = make_leg_units("fafs", {"K_G": 3800.0}, period_s=DT)
    dq = simulate(units, [4000.0] * 6)
    assert np.max(np.abs(dq[2.0])) < 0.02 * np.max(np.abs(dq[0.2]))


def test_toy_plant_table_1_synchronizes_with_gravity_offset() -> None:
    """Table 1 gains: K^G + D^G(0) = 500 N of ~4000 N gravity. The ring terms synchronize the
    legs (eps -> 0) while the common error settles where K_r r balances the gravity mismatch:
    r = (G - K^G - D^G) / K_r, dq = r / Lambda, a few mm (as the paper's Table 2).
    """
    gravity = [4000.0 + 50.0 * i for i in range(6)]
    units = make_leg_units("fafs", {}, period_s=DT)
    dq = simulate(units, gravity)
    spread = {t: float(np.ptp(v)) for t, v in dq.items()}
    assert spread[2.0] < 0.02 * spread[0.2]
    s = [u.state() for u in units]
    predicted = np.mean(
        [
            (g - 300.0 - si["D_G_hat"]) / (si["K_r_hat"] * 10.0)
            for g, si in zip(gravity, s, strict=True)
        ]
    )
    assert float(np.mean(dq[2.0])) == pytest.approx(predicted, rel=0.05)
    assert 0.005 < predicted < 0.008


def test_cycle_time_six_units() -> None:
    """Measured, printed (not asserted): prepare + update of six units per cycle."""
    for config in ({}, {"coupling": "normalized", "q0_m": 3.2, "sign_mode": "sat"}):
        units = make_leg_units("fafs", config, period_s=DT)
        meas = [Measurement(3.5 + 0.001 * i, 0.01) for i in range(6)]
        des = Desired(3.5, 0.02, 0.1)
        n = 5000
        start = time.perf_counter()
        for k in range(n):
            ex = [u.prepare(k * DT, meas[i], des) for i, u in enumerate(units)]
            for i, u in enumerate(units):
                u.update(ex[i - 1], ex[(i + 1) % 6])
        per_cycle_us = (time.perf_counter() - start) / n * 1e6
        print(f"fafs {config}: {per_cycle_us:.1f} us per cycle for six units")


@pytest.fixture()
def kin(params: PlatformParams) -> Kinematics:
    return Kinematics(params.base_joints_m, params.top_joints_m)
