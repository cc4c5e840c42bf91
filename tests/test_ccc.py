"""The law of ref. [23] (eqs. 16-17): its gains against conditions (1)-(2), a hand-worked cycle,
and the gravity sag it has by design."""

from __future__ import annotations

import numpy as np
import pytest

from hil.controllers import Desired, Exchange, Measurement, make_leg_units
from hil.controllers.ccc import CccConfig, condition_bounds
from hil.node.trajectory import HoldTrajectory, paper_trajectory
from hil.platform.dynamics import Dynamics
from hil.platform.params import PlatformParams
from hil.runs.lockstep import LoopConfig, run_lockstep
from tests.test_fafs import _mutable_reachable

DT = 0.001


@pytest.fixture(scope="module")
def bounds():  # type: ignore[no-untyped-def]
    return condition_bounds()


def test_default_gains_satisfy_conditions_1_and_2(bounds) -> None:  # type: ignore[no-untyped-def]
    """The documented computation: M_i in 649.9 .. 811.9 kg, C_i in -17.0 .. 45.1 N s/m."""
    assert bounds.m_min_kg == pytest.approx(649.9, abs=0.1)
    assert bounds.m_max_kg == pytest.approx(811.9, abs=0.1)
    assert bounds.c_min_n_s_m == pytest.approx(-17.0, abs=0.1)
    assert bounds.c_max_n_s_m == pytest.approx(45.1, abs=0.1)
    assert bounds.k_r_unity_n_s_m == 0.0
    assert bounds.k_r_normalized_n_s_m == pytest.approx(76.0, abs=0.1)
    cfg = CccConfig()
    assert all(bounds.satisfied_by(cfg).values())
    normalized = CccConfig(coupling="normalized", q0_m=3.1538)
    assert all(bounds.satisfied_by(normalized).values())
    # ... and the check does refuse gains that miss them
    assert not bounds.satisfied_by(CccConfig(D_M=50.0))["(2) D_M"]
    assert not bounds.satisfied_by(CccConfig(K_C=100.0))["(2) D_C"]
    assert not bounds.satisfied_by(CccConfig(coupling="normalized", q0_m=3.0, K_r=50.0))["(1) K_r"]


def test_bounds_against_the_dynamics_at_a_pose(bounds, params: PlatformParams) -> None:  # type: ignore[no-untyped-def]
    """M_i is the diagonal of J^-T M J^-1, computed here independently at two trajectory
    points; C_i = dM_i/dt / 2 by a time difference along the trajectory."""
    dyn = Dynamics(params)
    path = paper_trajectory(blend_s=0.05)

    def m_diag(t: float) -> np.ndarray:
        pose = path.sample(t)[0]
        terms = dyn.terms(pose, np.zeros(6))
        m_q = np.linalg.solve(terms.jacobian.T, np.linalg.solve(terms.jacobian.T, terms.mass).T)
        return np.diag(m_q)

    for t in (0.5, 3.5):
        assert np.all((bounds.m_min_kg <= m_diag(t)) & (m_diag(t) <= bounds.m_max_kg))
        c = 0.5 * (m_diag(t + 1e-4) - m_diag(t - 1e-4)) / 2e-4
        assert np.all((bounds.c_min_n_s_m - 1e-6 <= c) & (c <= bounds.c_max_n_s_m + 1e-6))


def test_hand_worked_cycle_has_no_gravity_term_and_fixed_gains() -> None:
    """(16)-(17) by hand, c = 1: the fafs cycle of tests/test_fafs.py without K^G, D^G."""
    unit = make_leg_units("ccc", {}, period_s=DT)[2]
    # dq = 0.01, dq_dot = 0.1; eps_i - eps_{i-1} = -0.005; e = 0.01; e_dot = 0.05
    # u = 0.25; r = 0.15; u_dot = 3.0  (see test_fafs.test_hand_worked_cycles_unity_coupling)
    for k in range(2):
        unit.prepare(k * DT, Measurement(3.49, 0.1), Desired(3.5, 0.2, 0.5))
        force = unit.update(Exchange(0.02, 0.05), Exchange(0.005, -0.05))
        if k == 0:
            k_n = 100.0 * 3.0 + 40.0 * 0.25  # (17): D^M |a| + D^C |b|
            tau = 731.0 * 3.0 + 14.0 * 0.25 + k_n + 5e4 * 0.15 + 5e4 * (-0.005)  # (16)
            assert force == pytest.approx(tau, rel=1e-12)
    state = unit.state()
    assert not any(key.endswith("_hat") for key in state)  # nothing adapts
    # cycle 2: only the integral of (10) moved: e = 0.01 - 10 * 5e-6, r = 0.1495
    k_n = 100.0 * 3.0 + 40.0 * 0.2495
    tau = 731.0 * 3.0 + 14.0 * 0.2495 + k_n + 5e4 * 0.1495 + 5e4 * (-0.005)
    assert force == pytest.approx(tau, rel=1e-12)


def test_units_are_isolated() -> None:
    units = make_leg_units("ccc", {}, period_s=DT)
    reach = [_mutable_reachable(u) for u in units]
    for i in range(6):
        for j in range(i + 1, 6):
            assert not reach[i].keys() & reach[j].keys(), (i, j)


def test_sags_under_gravity_by_design() -> None:
    """Holding a pose over the bus: no gravity term, so r carries the weight; the legs settle
    about G_i / (K_r Lambda) short (G_i 3250 .. 3940 N at this pose: 6.5 .. 7.9 mm), together."""
    start = paper_trajectory().sample(0.0)[0]
    run = run_lockstep(
        LoopConfig(
            controller="ccc", duration_s=1.0, trajectory=HoldTrajectory(start), initial_pose=start
        )
    )
    sag = run.log.dq[run.log.t_s > 0.8]
    assert sag.min() > 6.0e-3 and sag.max() < 8.5e-3
    assert np.ptp(sag[-1]) < 2e-3  # synchronized: the same order for every leg
