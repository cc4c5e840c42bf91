"""Plant benchmark: real-time factor at 1 kHz, energy drift, and accuracy against a 16x finer step.

Run: ``make bench-plant`` (``python -m benchmarks.plant_bench``). Prints figures, asserts nothing.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from hil.platform.params import load_params
from plant_emulator.plant import Plant

PERIOD_S = 1e-3
MOVING = (
    np.array([0.05, 0.02, 2.6, 0.02, -0.01, 0.03]),
    np.array([0.1, -0.05, 0.2, 0.05, 0.02, -0.03]),
)


def _forces(f_eq: np.ndarray, k: int) -> np.ndarray:
    """Equilibrium plus sines of a few hundred newtons, different per leg."""
    t = k * PERIOD_S
    return f_eq + 300.0 * np.sin(2 * np.pi * (1.0 + 0.37 * np.arange(6)) * t + np.arange(6))


def realtime_factor(integrator: str, substeps: int, sim_s: float = 5.0) -> float:
    plant = Plant(load_params(), integrator=integrator, substeps=substeps)  # type: ignore[arg-type]
    f_eq = plant.equilibrium_forces()
    plant.step(f_eq, PERIOD_S)  # compile outside the timing
    n = int(sim_s / PERIOD_S)
    t0 = time.perf_counter()
    for k in range(n):
        plant.step(_forces(f_eq, k), PERIOD_S)
    return sim_s / (time.perf_counter() - t0)


def energy_drift_per_s(integrator: str, substeps: int, sim_s: float = 10.0) -> float:
    params = replace(load_params(), gravity_m_s2=np.zeros(3))
    plant = Plant(params, integrator=integrator, substeps=substeps)  # type: ignore[arg-type]
    plant.set_state(*MOVING)
    e0 = plant.energy()[0]
    for _ in range(int(sim_s / PERIOD_S)):
        plant.step(np.zeros(6), PERIOD_S)
    return abs(plant.energy()[0] - e0) / e0 / sim_s


def pose_error(integrator: str, substeps: int, sim_s: float = 1.0) -> tuple[float, float]:
    runs = []
    for sub in (substeps, 16 * substeps):
        plant = Plant(load_params(), integrator=integrator, substeps=sub)  # type: ignore[arg-type]
        f_eq = plant.equilibrium_forces()
        for k in range(int(sim_s / PERIOD_S)):
            plant.step(_forces(f_eq, k), PERIOD_S)
        runs.append(plant.pose)
    err = np.abs(runs[0] - runs[1])
    return float(err[:3].max()), float(err[3:].max())


def spin_share() -> float:
    """Axial over transverse inertia of a leg: the bound on the neglected spin energy share."""
    p = load_params()
    axial = p.lower.inertia_axial_kg_m2 + p.upper.inertia_axial_kg_m2
    return axial / (p.lower.inertia_transverse_kg_m2 + p.upper.inertia_transverse_kg_m2)


def main() -> None:
    print("Plant benchmark (1 kHz control period, forces held per period)")
    print(
        f"{'integrator':22} {'substeps':>8} {'realtime x':>11} {'energy drift/s':>15} "
        f"{'pose err m':>11} {'pose err rad':>12}"
    )
    for integrator, substeps in (
        ("rk4", 1),
        ("rk4", 2),
        ("rk4", 4),
        ("semi-implicit-euler", 1),
        ("semi-implicit-euler", 8),
    ):
        rt = realtime_factor(integrator, substeps)
        drift = energy_drift_per_s(integrator, substeps)
        e_lin, e_ang = pose_error(integrator, substeps)
        print(
            f"{integrator:22} {substeps:>8} {rt:>11.1f} {drift:>15.2e} "
            f"{e_lin:>11.2e} {e_ang:>12.2e}"
        )
    print(
        "targets: realtime >= 10x, energy drift <= 1e-6 per simulated s, pose error <= 1e-6 m/rad"
    )
    print(f"neglected leg spin: axial/transverse inertia = {spin_share():.2%}")


if __name__ == "__main__":
    main()
