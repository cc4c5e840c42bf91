"""The plant: state, fixed-step integration, and the public stepping API (no CAN here).

Example::

    from plant_emulator.plant import Plant
    plant = Plant.from_file()                    # the paper's platform, at home, at rest
    f = plant.equilibrium_forces()               # leg forces that hold it (~4079 N each)
    plant.step(f + 100.0, dt_s=0.001)            # six leg forces held for one millisecond
    print(plant.pose, plant.leg_lengths, plant.leg_velocities)
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.platform.dynamics import Dynamics, DynamicsTerms
from hil.platform.errors import ParameterError, StateError
from hil.platform.kinematics import Kinematics, pose_rate_from_twist
from hil.platform.params import MAX_TILT_RAD, PlatformParams, load_params
from plant_emulator import kernel

FloatArray = NDArray[np.float64]
Integrator = Literal["rk4", "semi-implicit-euler"]
INTEGRATORS: tuple[str, ...] = ("rk4", "semi-implicit-euler")
Backend = Literal["compiled", "numpy"]


def _vector(name: str, value: ArrayLike, size: int) -> FloatArray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (size,):
        raise StateError(f"{name}: expected {size} values, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise StateError(f"{name}: non-finite value in {arr.tolist()}")
    return arr.copy()


def _read_only(arr: FloatArray) -> FloatArray:
    view = arr.view()
    view.flags.writeable = False
    return view


def _kernel_args(d: Dynamics) -> tuple[object, ...]:
    """The platform constants in the order the compiled kernel takes them."""
    return (d.base, d.top, d.g, d.m_p, d.inertia_body, d.m_l, d.m_u, d.d_l, d.d_u, d.c0)


class Plant:
    """Rigid-body Stewart platform: six leg forces in, pose/twist and leg states out.

    The state is ``(pose, twist)`` with ``pose = [X, Y, Z, alpha, beta, gamma]`` and
    ``twist = [v, omega]`` (world frame). :meth:`step` holds the given forces constant over
    ``dt_s`` and advances with ``substeps`` fixed steps of the chosen integrator.
    """

    def __init__(
        self,
        params: PlatformParams,
        *,
        substeps: int = 2,
        integrator: Integrator = "rk4",
        pose: ArrayLike | None = None,
        twist: ArrayLike | None = None,
        backend: Backend = "compiled",
    ) -> None:
        _check_options(substeps, integrator, backend)
        self.params = params
        self.dynamics = Dynamics(params)
        self.kinematics = Kinematics(params.base_joints_m, params.top_joints_m)
        self.substeps = substeps
        self.integrator: Integrator = integrator
        self.backend: Backend = backend
        self._kernel_args = _kernel_args(self.dynamics)
        self.time_s = 0.0
        self._pose = np.array(params.home_pose, dtype=float)
        self._twist = np.zeros(6)
        # the compiled step writes the new state here, then the two swap (no allocation)
        self._next_pose = np.empty(6)
        self._next_twist = np.empty(6)
        self._version = 0  # bumped on every state change: the leg state below is of one state
        self._geometry_version = -1
        self._trig = np.empty((2, 3))
        self._rot = np.empty((3, 3))
        self._lever = np.empty((6, 3))
        self._lengths = np.empty(6)
        self._jac = np.empty((6, 6))
        self._rates = np.empty(6)
        self._lengths_view = _read_only(self._lengths)
        self._rates_view = _read_only(self._rates)
        self.set_state(self._pose if pose is None else pose, twist)

    @classmethod
    def from_file(cls, path: str | Path | None = None, **kwargs: object) -> Plant:
        """Build a plant from a parameter file (``None``: the shipped paper platform)."""
        return cls(load_params(path), **kwargs)  # type: ignore[arg-type]

    # --- state -----------------------------------------------------------------------------
    def set_state(self, pose: ArrayLike, twist: ArrayLike | None = None) -> None:
        """Set pose and twist (default: at rest). Refuses a pose outside the stroke."""
        p = _vector("pose", pose, 6)
        nu = np.zeros(6) if twist is None else _vector("twist", twist, 6)
        if abs(p[4]) > MAX_TILT_RAD:
            raise StateError(f"pose: beta {p[4]:.4f} rad exceeds the limit {MAX_TILT_RAD} rad")
        lengths = self.kinematics.inverse(p)
        lo, hi = self.params.stroke_min_m, self.params.stroke_max_m
        bad = np.flatnonzero((lengths < lo) | (lengths > hi))
        if bad.size:
            i = int(bad[0])
            raise StateError(
                f"pose {p.tolist()}: leg {i + 1} length {lengths[i]:.6f} m is outside the stroke "
                f"[{lo}, {hi}] m"
            )
        self._pose, self._twist = p, nu
        self._version += 1

    @property
    def pose(self) -> FloatArray:
        return self._pose.copy()

    @property
    def twist(self) -> FloatArray:
        return self._twist.copy()

    @property
    def pose_rate(self) -> FloatArray:
        """Time derivative of the pose (Euler-angle rates)."""
        return pose_rate_from_twist(self._pose, self._twist)

    @property
    def leg_lengths(self) -> FloatArray:
        return self.leg_state()[0].copy()

    @property
    def leg_velocities(self) -> FloatArray:
        return self.leg_state()[1].copy()

    def leg_state(self) -> tuple[FloatArray, FloatArray]:
        """``(leg_lengths, leg_velocities)`` as read-only views, computed once per state and
        overwritten in place when the state changes (copy what must outlive a step).

        The same floating-point results as ``kinematics.inverse(pose)`` and
        ``kinematics.jacobian(pose) @ twist``: numpy's cos/sin and BLAS products, the
        elementwise rest compiled (:func:`kernel.leg_geometry`), without their temporaries."""
        if self._geometry_version != self._version:
            pose = self._pose
            trig = self._trig
            np.cos(pose[3:], out=trig[0])
            np.sin(pose[3:], out=trig[1])
            kernel.rotation_from_trig(trig[0], trig[1], self._rot)
            kin = self.kinematics
            np.matmul(kin.top, self._rot.T, out=self._lever)
            kernel.leg_geometry(pose, self._lever, kin.base, self._lengths, self._jac)
            np.matmul(self._jac, self._twist, out=self._rates)
            self._geometry_version = self._version
        return self._lengths_view, self._rates_view

    def terms(self) -> DynamicsTerms:
        return self.dynamics.terms(self._pose, self._twist)

    def energy(self) -> tuple[float, float]:
        """``(kinetic, potential)`` in joules."""
        return (
            self.dynamics.kinetic_energy(self._pose, self._twist),
            self.dynamics.potential_energy(self._pose),
        )

    def equilibrium_forces(self) -> FloatArray:
        """Leg forces that hold the current pose at rest (``J^T f = h(x, 0)``)."""
        return self.dynamics.inverse_dynamics(self._pose, np.zeros(6), np.zeros(6))

    def set_payload(self, mass_kg: float, *, scale_inertia: bool = True) -> None:
        """Change the platform mass mid-run (a payload picked up or dropped), keeping pose and
        twist; the platform inertia scales with the mass ratio if ``scale_inertia`` (same shape
        of body, same centre of mass). The leg bodies and the geometry are unchanged."""
        if (
            isinstance(mass_kg, bool)
            or not isinstance(mass_kg, int | float)
            or not math.isfinite(mass_kg)
            or mass_kg <= 0
        ):
            raise ParameterError(
                f"parameter 'platform.mass_kg': value {mass_kg!r} must be a finite number > 0"
            )
        if not isinstance(scale_inertia, bool):
            raise ParameterError(
                f"parameter 'scale_inertia': value {scale_inertia!r} must be true or false"
            )
        old = self.params
        ratio = float(mass_kg) / old.platform_mass_kg
        inertia = np.array(old.platform_inertia_kg_m2, dtype=float)
        params = dataclasses.replace(
            old,
            platform_mass_kg=float(mass_kg),
            platform_inertia_kg_m2=inertia * ratio if scale_inertia else inertia,
        )
        dynamics = Dynamics(params)
        self._kernel_args = _kernel_args(dynamics)
        self.params, self.dynamics = params, dynamics

    # --- stepping --------------------------------------------------------------------------
    def step(self, forces_n: ArrayLike, dt_s: float) -> None:
        """Advance by ``dt_s`` with the six leg forces held constant (zero-order hold)."""
        f = _vector("forces_n", forces_n, 6)
        if not (isinstance(dt_s, int | float) and math.isfinite(dt_s) and dt_s > 0):
            raise StateError(f"dt_s: value {dt_s!r} must be a finite number > 0")
        self._step(f, float(dt_s))

    def _step(self, f: FloatArray, dt_s: float, substeps: int | None = None) -> None:
        """The work of :meth:`step` for six forces of the right shape (``substeps``: this call
        only, default :attr:`substeps`); checks that they and the result are finite."""
        n = self.substeps if substeps is None else substeps
        h = dt_s / n
        if self.backend == "compiled":
            pose, twist = self._next_pose, self._next_twist
            method = 0 if self.integrator == "rk4" else 1
            status = kernel.step_state(
                self._pose, self._twist, pose, twist, f, h, n, method, *self._kernel_args
            )
            if status == kernel.STEP_BAD_FORCE:
                raise StateError(f"forces_n: non-finite value in {f.tolist()}")
            self._next_pose, self._next_twist = self._pose, self._twist
        else:
            if not np.all(np.isfinite(f)):
                raise StateError(f"forces_n: non-finite value in {f.tolist()}")
            pose, twist = self._numpy_steps(f, h, n)
            status = (
                kernel.STEP_OK
                if np.all(np.isfinite(pose)) and np.all(np.isfinite(twist))
                else kernel.STEP_DIVERGED
            )
        if status == kernel.STEP_DIVERGED:
            raise StateError(f"integration diverged at t = {self.time_s:.6f} s")
        self._pose, self._twist = pose, twist
        self._version += 1
        self.time_s += dt_s

    def _numpy_steps(self, f: FloatArray, h: float, substeps: int) -> tuple[FloatArray, FloatArray]:
        pose, twist = self._pose, self._twist
        advance = self._rk4 if self.integrator == "rk4" else self._symplectic
        for _ in range(substeps):
            pose, twist = advance(pose, twist, f, h)
        return pose, twist

    def _derivative(
        self, pose: FloatArray, twist: FloatArray, f: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        return pose_rate_from_twist(pose, twist), self.dynamics.acceleration(pose, twist, f)

    def _rk4(
        self, pose: FloatArray, twist: FloatArray, f: FloatArray, h: float
    ) -> tuple[FloatArray, FloatArray]:
        k1p, k1v = self._derivative(pose, twist, f)
        k2p, k2v = self._derivative(pose + 0.5 * h * k1p, twist + 0.5 * h * k1v, f)
        k3p, k3v = self._derivative(pose + 0.5 * h * k2p, twist + 0.5 * h * k2v, f)
        k4p, k4v = self._derivative(pose + h * k3p, twist + h * k3v, f)
        return (
            pose + (h / 6.0) * (k1p + 2.0 * k2p + 2.0 * k3p + k4p),
            twist + (h / 6.0) * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
        )

    def _symplectic(
        self, pose: FloatArray, twist: FloatArray, f: FloatArray, h: float
    ) -> tuple[FloatArray, FloatArray]:
        """Semi-implicit Euler: velocity first, then position with the new velocity."""
        twist = twist + h * self.dynamics.acceleration(pose, twist, f)
        return pose + h * pose_rate_from_twist(pose, twist), twist


def _check_options(substeps: object, integrator: object, backend: object) -> None:
    """:class:`Plant`'s options, each refused with its name, value and what it must be."""
    if backend not in ("compiled", "numpy"):
        raise ParameterError(
            f"parameter 'backend': value {backend!r} is not one of ['compiled', 'numpy']"
        )
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise ParameterError(f"parameter 'substeps': value {substeps!r} must be an integer >= 1")
    if integrator not in INTEGRATORS:
        raise ParameterError(
            f"parameter 'integrator': value {integrator!r} is not one of {list(INTEGRATORS)}"
        )
