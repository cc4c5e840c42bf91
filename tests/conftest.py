"""Shared fixtures: the paper platform, independent reference formulas."""

from __future__ import annotations

import os

import numpy as np
import pytest

import hil  # noqa: F401  (first: python-can's asammdf import deferred, hil.mf4_deferred)
from hil.platform.params import PlatformParams, load_params

# tests/socketcan needs a kernel with real vcan: tools/vcan/run-tier.sh runs it (natively, or in
# a QEMU microVM) with STEWART_SOCKETCAN_TIER=1. A plain `pytest` leaves it out.
collect_ignore = [] if os.environ.get("STEWART_SOCKETCAN_TIER") == "1" else ["socketcan"]


@pytest.fixture(scope="session")
def params() -> PlatformParams:
    return load_params()


def paper_pose(t: float) -> np.ndarray:
    """The paper's workspace trajectory, eqs. (30)-(34), written out independently for tests."""
    x = (
        0.1
        if t <= 1
        else 0.2 * t - 0.1
        if t <= 2
        else 0.3
        if t <= 3
        else -0.2 * t + 0.9
        if t <= 4
        else 0.1
    )
    y = (
        0.1
        if t <= 2
        else 0.2 * t - 0.3
        if t <= 3
        else 0.3
        if t <= 4
        else -0.2 * t + 1.1
        if t <= 5
        else 0.1
    )
    z = 0.5 * t + 2.5 if t <= 1 else 3.0
    a = 0.0 if t <= 1 else 0.025 * t - 0.025 if t <= 5 else 0.1
    return np.array([x, y, z, a, 0.0, 0.0])


@pytest.fixture(autouse=True)
def _no_python_can_configuration(monkeypatch: pytest.MonkeyPatch) -> None:
    """The commands read python-can's configuration (hil.bus.config): a developer's ~/.canrc
    or CAN_* variables must not change which bus a test opens. Tests of that configuration
    set their own."""
    import can.util

    for key in [k for k in os.environ if k.startswith("CAN_")]:
        monkeypatch.delenv(key)
    monkeypatch.setattr(can.util, "CONFIG_FILES", [])
