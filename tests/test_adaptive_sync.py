"""A-S control: signs at equilibrium, the adaptation moving toward the truth, the all-feedback
capability of the node, and the units' isolation."""

from __future__ import annotations

import can
import numpy as np
import pytest

from hil.controllers import (
    ControllerConfigError,
    ControllerInputError,
    ControllerStateError,
    Desired,
    Measurement,
    make_leg_units,
)
from hil.controllers.regressor import true_parameters
from hil.node.controller_node import ControllerNode
from hil.node.joint_trajectory import JointTrajectory
from hil.node.monitor import LOSSY_BUS
from hil.node.trajectory import paper_trajectory
from hil.platform.kinematics import Kinematics
from hil.platform.params import PlatformParams
from hil.protocol.codec import Protocol
from hil.runs.lockstep import LoopConfig, RunResult, run_lockstep
from plant_emulator.plant import Plant
from tests.test_fafs import _mutable_reachable

DT = 0.001


def _cycle(units: list, k: int, q: np.ndarray, q_dot: np.ndarray, desired: list) -> list[float]:
    """One cycle as the node runs it: every other leg observed, then prepare and update."""
    forces = []
    for i, unit in enumerate(units):
        for j in range(6):
            if j != i:
                unit.observe(j + 1, Measurement(q[j], q_dot[j]), desired[j])
        unit.prepare(k * DT, Measurement(q[i], q_dot[i]), desired[i])
        forces.append(unit.update((0.0, 0.0), (0.0, 0.0)))
    return forces


def test_at_rest_on_target_with_true_masses_gives_the_equilibrium_forces(
    params: PlatformParams,
) -> None:
    """r = 0 and eps = 0, theta_hat = theta: tau = Y(x, 0, 0) theta, the static forces, which
    the plant computes independently (virtual work); so the signs of the law are right."""
    m_p, m_u, m_l = true_parameters(params)
    units = make_leg_units(
        "as", {"theta_p_0": m_p, "theta_u_0": m_u, "theta_l_0": m_l}, period_s=DT
    )
    pose = paper_trajectory().sample(0.0)[0]
    plant = Plant(params)
    plant.set_state(pose)
    q = plant.leg_lengths
    desired = [Desired(float(x), 0.0, 0.0) for x in q]
    forces = _cycle(units, 0, q, np.zeros(6), desired)
    assert np.allclose(forces, plant.equilibrium_forces(), rtol=1e-9)
    # one leg short by 1 mm: more extension force on it (K_r Lambda dq + K_e terms)
    units = make_leg_units("as", {}, period_s=DT)
    short = q.copy()
    short[2] -= 1e-3
    f_short = _cycle(units, 0, short, np.zeros(6), desired)
    units = make_leg_units("as", {}, period_s=DT)
    f_on = _cycle(units, 0, q, np.zeros(6), desired)
    assert f_short[2] - f_on[2] > 2e5 * 10 * 1e-3


@pytest.fixture(scope="module")
def short_run() -> RunResult:
    return run_lockstep(LoopConfig(controller="as", duration_s=0.3))


def test_estimates_move_toward_the_true_masses(short_run: RunResult) -> None:
    log = short_run.log
    assert log.estimates is not None and log.estimate_truth is not None
    assert log.estimates.shape == (len(log.t_s), 3)
    truth = log.estimate_truth
    assert np.allclose(truth, [1216.9, 51.81, 92.11])
    start = np.array([1000.0, 40.0, 80.0])
    err0 = np.abs(start - truth) / truth
    err = np.abs(log.estimates[-1] - truth) / truth
    assert np.all(err < err0)  # every mass closer than theta_hat(0)
    assert err[0] < 0.05  # the platform (the gravity directions) within 5 % in 0.3 s
    # six replicas, identical inputs on a lossless bus: identical estimates
    assert short_run.stats["estimate_replica_spread_rel"]["max"] == 0.0
    assert short_run.stats["ports_others_feedback_missing"] == {i: 0 for i in range(1, 7)}


def test_tracks_the_trajectory(short_run: RunResult) -> None:
    """After the start transient (platform at rest, trajectory at 0.5 m/s) the legs track
    within 0.3 mm by 0.2 s and 0.1 mm at 0.3 s: the feedforward Y theta_hat carries the weight."""
    t = short_run.log.t_s
    assert np.abs(short_run.log.dq[t > 0.2]).max() < 3e-4
    assert np.abs(short_run.log.dq[-1]).max() < 1e-4


def test_node_hands_every_legs_feedback_to_an_all_feedback_unit(params: PlatformParams) -> None:
    proto = Protocol.load()
    table = JointTrajectory(
        paper_trajectory(), Kinematics(params.base_joints_m, params.top_joints_m)
    ).tabulate(DT, 0.01)
    desired = [table.desired(k) for k in range(len(table))]
    feedback_ids = {proto.message(f"FEEDBACK_FD_{i}").frame_id for i in range(1, 7)}
    with can.Bus(interface="virtual", channel="as-node-test") as bus:
        nodes = {
            name: ControllerNode(
                dict(enumerate(make_leg_units(name, period_s=DT), start=1)),
                desired,
                bus,
                proto,
                fd=True,
                period_s=DT,
                force_limit_n=5e4,
            )
            for name in ("as", "fafs")
        }
        filters = {n: {f["can_id"] for f in node.can_filters()} for n, node in nodes.items()}
        assert feedback_ids <= filters["as"] and feedback_ids <= filters["fafs"]
        # every A-S port listens to all six FEEDBACK frames; no fafs port does
        watched = nodes["as"]._feedback_all
        assert set(watched) == feedback_ids
        assert all(len(ports) == 6 for _, ports in watched.values())
        assert nodes["fafs"]._feedback_all == {}
        assert all(p.desired_all is None for p in nodes["fafs"].ports.values())


def test_lost_frames_use_held_values_and_are_counted() -> None:
    run = run_lockstep(
        LoopConfig(
            controller="as",
            duration_s=0.3,
            frame_loss=0.01,
            frame_loss_seed=3,
            monitor=LOSSY_BUS,
        )
    )
    assert run.stats["frames_dropped"] > 10
    assert sum(run.stats["ports_others_feedback_missing"].values()) > 0
    assert run.stats["estimate_replica_spread_rel"]["max"] > 0.0  # replicas missing frames differ
    t = run.log.t_s
    assert np.abs(run.log.dq[t > 0.2]).max() < 5e-4


def test_contract_of_observe_and_config() -> None:
    fafs = make_leg_units("fafs", period_s=DT)[0]
    with pytest.raises(ControllerStateError, match="needs_all_feedback"):
        fafs.observe(2, Measurement(3.5, 0.0), Desired(3.5, 0.0, 0.0))
    unit = make_leg_units("as", period_s=DT)[0]
    with pytest.raises(ControllerInputError, match="own measurement"):
        unit.observe(1, Measurement(3.5, 0.0), Desired(3.5, 0.0, 0.0))
    with pytest.raises(ControllerInputError, match=r"outside 1 \.\. 6"):
        unit.observe(7, Measurement(3.5, 0.0), Desired(3.5, 0.0, 0.0))
    with pytest.raises(ControllerInputError, match="non-finite"):
        unit.observe(2, Measurement(float("nan"), 0.0), Desired(3.5, 0.0, 0.0))
    with pytest.raises(ControllerStateError, match=r"observe\(\) was not called for legs \[2"):
        unit.prepare(0.0, Measurement(3.5, 0.0), Desired(3.5, 0.0, 0.0))
    with pytest.raises(ControllerConfigError, match="p_0"):
        make_leg_units("as", {"p_0": 1.0, "k_0": 0.5})
    with pytest.raises(ControllerConfigError, match="params_path"):
        make_leg_units("as", {"params_path": 3.0})


def test_units_are_isolated() -> None:
    units = make_leg_units("as", period_s=DT)
    reach = [_mutable_reachable(u) for u in units]
    for i in range(6):
        for j in range(i + 1, 6):
            assert not reach[i].keys() & reach[j].keys(), (i, j)


def test_split_over_two_controller_loops_gives_the_in_process_payloads() -> None:
    """Legs 1-3 and 4-6 in two loops (threads, one virtual channel): each A-S unit still gets
    every leg's feedback and command from the bus, so every payload is as in one process."""
    import threading
    import uuid

    from hil.runs.lockstep import BusConfig
    from hil.runs.processes import run_controller, serve_emulator

    nmt = Protocol.load().message("NMT").frame_id
    channel = f"as-split-{uuid.uuid4().hex}"
    cfg = LoopConfig(controller="as", duration_s=0.1, bus=BusConfig("virtual", channel))
    reference = run_lockstep(LoopConfig(controller="as", duration_s=0.1)).frames
    errors: list[BaseException] = []

    def run(fn) -> None:  # type: ignore[no-untyped-def]
        try:
            fn()
        except BaseException as exc:  # surfaced by the assert below
            errors.append(exc)

    with can.Bus(interface="virtual", channel=channel) as tap:
        threads = [
            threading.Thread(target=run, args=(lambda: serve_emulator(cfg, timeout_s=20),)),
            threading.Thread(
                target=run,
                args=(
                    lambda: run_controller(cfg, legs=(4, 5, 6), sync_master=False, timeout_s=20),
                ),
            ),
        ]
        for t in threads:
            t.start()
        run(lambda: run_controller(cfg, legs=(1, 2, 3), sync_master=True, timeout_s=20))
        for t in threads:
            t.join(60)
        frames: dict[int, list[bytes]] = {}
        while (msg := tap.recv(timeout=0)) is not None:
            frames.setdefault(msg.arbitration_id, []).append(bytes(msg.data))
    assert not errors, errors
    assert {k: v for k, v in frames.items() if k != nmt} == {
        k: v for k, v in reference.items() if k != nmt
    }


def test_a_model_without_the_leg_bodies_leaves_them_out_of_the_law(params: PlatformParams) -> None:
    """``model = "platform_only"`` (the campaigns' model mismatch): at rest on target with the
    true masses, the force is the platform's share of the static forces only -- the leg bodies'
    weight is missing -- and the leg parts' estimates never move (their columns are zero)."""
    m_p, m_u, m_l = true_parameters(params)
    masses = {"theta_p_0": m_p, "theta_u_0": m_u, "theta_l_0": m_l}
    pose = paper_trajectory().sample(0.0)[0]
    plant = Plant(params)
    plant.set_state(pose)
    q = plant.leg_lengths
    desired = [Desired(float(x), 0.0, 0.0) for x in q]
    exact = _cycle(make_leg_units("as", masses, period_s=DT), 0, q, np.zeros(6), desired)
    units = make_leg_units("as", {**masses, "model": "platform_only"}, period_s=DT)
    platform = _cycle(units, 0, q, np.zeros(6), desired)
    # the same with massless legs in the exact model: what the platform alone needs
    light = make_leg_units(
        "as", {"theta_p_0": m_p, "theta_u_0": 1e-3, "theta_l_0": 1e-3}, period_s=DT
    )
    alone = _cycle(light, 0, q, np.zeros(6), desired)
    assert np.allclose(platform, alone, rtol=1e-4)
    assert np.all(np.asarray(exact) - np.asarray(platform) > 500.0)  # the legs' weight missing
    run = run_lockstep(
        LoopConfig(controller="as", duration_s=0.2, controller_config={"model": "platform_only"})
    )
    assert run.log.estimates is not None
    assert np.all(run.log.estimates[:, 1] == 40.0) and np.all(run.log.estimates[:, 2] == 80.0)
    assert run.log.estimates[-1, 0] != 1000.0  # the platform's estimate adapts
    with pytest.raises(ControllerConfigError, match=r"as config 'model': value 'legs'"):
        make_leg_units("as", {"model": "legs"})
