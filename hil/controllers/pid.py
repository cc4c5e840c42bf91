"""The paper's PID baseline (MathWorks' Stewart platform demo), one independent unit per leg.

On the leg length q (m): ``e = q^d - q`` and

    F = Kp e + Ki integral(e) - Kd q_dot        (derivative on the measurement, not on e)

The integrator starts preloaded with the gravity share the demo uses,
``Ki integral(e)(0) = (m_lower + m_upper + 1.3 m_platform / 6) g``, so at ``t = 0`` with
``e = 0`` and ``q_dot = 0`` the force is exactly the preload. The integral is advanced by
forward Euler at the control period after the force is computed (as the fafs unit).

Gains: the demo's setup script has Kp = 2e6, Ki = 1e4, Kd = 4.5e4 (:data:`KD_DEMO`, default);
the paper's Table 1 prints Kd = 4500 (:data:`KD_PAPER_TABLE1`). Pass ``{"Kd": KD_PAPER_TABLE1}``
to run the printed value; a run's log should say which.

The unit publishes an exchange ``(dq, dq_dot)`` (i.e. ``c = 1``) so the bus traffic has the same
shape as the synchronized controllers', and ignores its neighbours' exchanges.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import TYPE_CHECKING

from hil.controllers.base import NONNEGATIVE, Exchange, LegUnit, build_config, gain

if TYPE_CHECKING:
    from hil.platform.params import PlatformParams

NAME = "pid"

KD_DEMO = 4.5e4
"""Kd of the demo's setup script (N s/m): the default."""
KD_PAPER_TABLE1 = 4500.0
"""Kd as the paper's Table 1 prints it (N s/m)."""
PLATFORM_SHARE_FACTOR = 1.3
"""The demo's preload counts 1.3 x the platform's weight share (m_platform / 6)."""


@dataclasses.dataclass(frozen=True)
class PidConfig:
    """PID gains and the masses of the gravity preload (defaults: the demo / the paper)."""

    Kp: float = gain(2.0e6, maximum=1e10)  # N/m
    Ki: float = gain(1.0e4, maximum=1e10)  # N/(m s)
    Kd: float = gain(KD_DEMO, maximum=1e9)  # N s/m
    lower_mass_kg: float = gain(92.11, NONNEGATIVE, maximum=1e5)
    upper_mass_kg: float = gain(51.81, NONNEGATIVE, maximum=1e5)
    platform_mass_kg: float = gain(1216.9, NONNEGATIVE, maximum=1e6)
    gravity_m_s2: float = gain(9.81, NONNEGATIVE, maximum=100.0)  # magnitude

    @property
    def preload_n(self) -> float:
        """Ki integral(e)(0): (m_lower + m_upper + 1.3 m_platform / 6) g."""
        share_kg = PLATFORM_SHARE_FACTOR * self.platform_mass_kg / 6.0
        return (self.lower_mass_kg + self.upper_mass_kg + share_kg) * self.gravity_m_s2


def parse_config(config: Mapping[str, object]) -> PidConfig:
    """Validate a mapping into :class:`PidConfig` (unknown key / non-positive gain refused)."""
    return build_config(PidConfig, NAME, config)


def config_from_params(params: PlatformParams) -> dict[str, float]:
    """The preload masses and gravity magnitude of a platform, as PID config entries."""
    return {
        "lower_mass_kg": params.lower.mass_kg,
        "upper_mass_kg": params.upper.mass_kg,
        "platform_mass_kg": params.platform_mass_kg,
        "gravity_m_s2": float(math.sqrt(sum(float(g) ** 2 for g in params.gravity_m_s2))),
    }


class PidUnit(LegUnit):
    """One leg's PID on leg length with a gravity-preloaded integrator."""

    __slots__ = ("_Kd", "_Ki", "_Kp", "_e", "_e_dot", "_force", "_integral", "_q_dot")

    controller_name = NAME

    def __init__(self, config: PidConfig, leg_index: int, leg_count: int, period_s: float) -> None:
        super().__init__(leg_index, leg_count, period_s)
        self._Kp = config.Kp
        self._Ki = config.Ki
        self._Kd = config.Kd
        self._integral = config.preload_n / config.Ki  # integral of e (m s), preloaded
        self._e = self._e_dot = self._q_dot = self._force = 0.0

    def _prepare(
        self,
        q_m: float,
        q_dot_m_s: float,
        qd_m: float,
        qd_dot_m_s: float,
        qd_ddot_m_s2: float,
    ) -> Exchange:
        e = qd_m - q_m
        e_dot = qd_dot_m_s - q_dot_m_s
        self._e, self._e_dot, self._q_dot = e, e_dot, q_dot_m_s
        return Exchange(e, e_dot)  # c = 1: same shape as the synchronized controllers

    def _update(
        self, prev_c_dq: float, prev_c_dq_dot: float, next_c_dq: float, next_c_dq_dot: float
    ) -> float:
        e = self._e
        force = self._Kp * e + self._Ki * self._integral - self._Kd * self._q_dot
        self._integral += self._period_s * e  # forward Euler, after the force
        self._force = force
        return force

    def _state(self) -> dict[str, float]:
        return {
            "e": self._e,
            "e_dot": self._e_dot,
            "integral": self._integral,
            "integral_force_n": self._Ki * self._integral,
            "tau_n": self._force,
        }


def make_units(config: Mapping[str, object], leg_count: int, period_s: float) -> list[LegUnit]:
    """Registry factory: ``leg_count`` independent :class:`PidUnit` s."""
    cfg = parse_config(config)
    return [PidUnit(cfg, i, leg_count, period_s) for i in range(leg_count)]
