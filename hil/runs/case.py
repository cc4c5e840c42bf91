"""One case of a campaign (``hil sweep``): its conditions as plain data, its lock-step run, its row.

A :class:`CaseSpec` is what a worker receives: the controller and its settings, the run's length
and profile, and the case's conditions (payload and mass mismatch on the plant only, drive
measurement noise, frame loss, control rate, a fault plan, a trajectory) with the seeds that the
campaign derived for it. :func:`loop_config` turns it into a :class:`~hil.runs.lockstep.LoopConfig`
(the same one for the campaign's row and for ``hil sweep --case ID``), :func:`run_case` runs it and
returns its row: the Table 2 metrics, how the run ended (:mod:`hil.runs.outcome`), the frames on
the bus, the frames lost and rejected, the wall time. :func:`run_case_row` is the function the
Dask workers call: a case that raises becomes a row with ``status = "error"`` and the traceback,
so one bad case never stops a campaign.

This module composes the emulator (through :mod:`hil.runs.lockstep`); ``hil/sweep/`` reaches the
loop only through here (README "Layout").
"""

from __future__ import annotations

import dataclasses
import math
import time
import traceback
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.analysis.metrics import ROWS
from hil.bus.lockstep_bus import INTERFACE as LOCKSTEP_BUS
from hil.logs.runlog import RunLog
from hil.node.monitor import LOSSY_BUS
from hil.platform.params import PlatformParams, load_params
from hil.runs.lockstep import BusConfig, LoopConfig, build_trajectory, run_lockstep
from hil.runs.outcome import Outcome, run_outcome

STATUSES = ("ok", "trip", "never_active", "error")
"""How a case ended: a normal end, a monitor trip, never active, or the case raised."""


@dataclass(frozen=True)
class CaseSpec:
    """Everything one case's run needs, as plain (picklable) data."""

    case_id: str
    controller: str  # registry name: fafs, as, ccc, pid
    settings: Mapping[str, object] = field(default_factory=dict)
    duration_s: float = 6.0
    profile: str = "fd-1M-8M"
    rate_hz: float | None = None  # None: the profile's
    payload: float = 0.0  # extra platform mass, fraction of the platform's (plant only)
    mismatch: float = 0.0  # the plant's leg bodies' masses and inertias x (1 + mismatch)
    noise: float = 0.0  # drive measurement noise, multiples of the wire resolution
    noise_seed: int = 0
    frame_loss: float = 0.0  # probability that a cyclic frame (not SYNC) is lost on the bus
    frame_loss_seed: int = 0
    faults: Mapping[str, Any] | None = None  # a [faults] table (seed included)
    trajectory: str | None = None  # a trajectory CSV (None: the paper's)
    blend_s: float = 0.05
    params_path: str | None = None
    table2_from_s: float = 1.0
    monitor: Mapping[str, Any] = field(default_factory=dict)
    # a configuration to start from (``hil compare --beyond``: its command line's bus, substeps,
    # run configuration...); the fields above that it has replace its values
    base: LoopConfig | None = None


@dataclass
class CaseResult:
    """A case's row, and (``keep_log``) its run log and statistics (``hil compare --beyond``)."""

    row: dict[str, Any]
    log: RunLog | None = None
    stats: dict[str, Any] | None = None
    outcome: Outcome | None = None


def payload_overrides(params: PlatformParams, fraction: float) -> dict[str, Any]:
    """Plant overrides for a payload of ``fraction`` x the platform mass, distributed like the
    platform (its inertia scales alike; the centre of mass stays where the top joints are)."""
    scale = 1.0 + fraction
    return {
        "platform.mass_kg": params.platform_mass_kg * scale,
        "platform.inertia_kg_m2": (np.asarray(params.platform_inertia_kg_m2) * scale).tolist(),
    }


def noise_overrides(params: PlatformParams, seed: int, factor: float = 1.0) -> dict[str, Any]:
    """Plant overrides: drive noise standard deviation = ``factor`` x the wire resolution."""
    return {
        "drive.position_noise_m": factor * params.drive.position_resolution_m,
        "drive.velocity_noise_m_s": factor * params.drive.velocity_resolution_m_s,
        "drive.noise_seed": seed,
    }


def plant_overrides(spec: CaseSpec, params: PlatformParams) -> dict[str, Any]:
    """The plant-only parameter changes of a case: payload (platform mass and inertia alike, the
    centre of mass stays put), mismatch of the leg bodies, measurement noise."""
    out: dict[str, Any] = {}
    if spec.payload:
        out.update(payload_overrides(params, spec.payload))
    if spec.mismatch:
        scale = 1.0 + spec.mismatch
        for part, body in (("lower", params.lower), ("upper", params.upper)):
            out[f"leg.{part}.mass_kg"] = body.mass_kg * scale
            inertia = (body.inertia_transverse_kg_m2,) * 2 + (body.inertia_axial_kg_m2,)
            out[f"leg.{part}.inertia_kg_m2"] = (np.asarray(inertia) * scale).tolist()
    if spec.noise:
        out.update(noise_overrides(params, spec.noise_seed, spec.noise))
    return out


def loop_config(spec: CaseSpec, *, record_path: Path | None = None) -> LoopConfig:
    """The case's lock-step configuration (validated: :class:`LoopConfig` checks itself)."""
    from hil.node.trajectory import load_csv_trajectory

    base = spec.base
    params = load_params(base.params_path if base is not None else spec.params_path)
    monitor = dict(base.monitor if base is not None else spec.monitor)
    if spec.frame_loss:  # losses are the condition, not a reason to stop
        monitor = {**monitor, **LOSSY_BUS}
    case: dict[str, Any] = {
        "controller": spec.controller,
        "controller_config": dict(spec.settings),
        "plant_overrides": plant_overrides(spec, params),
        "frame_loss": spec.frame_loss,
        "frame_loss_seed": spec.frame_loss_seed,
        "monitor": monitor,
        "record_path": record_path,
    }
    if base is not None:
        return dataclasses.replace(
            base,
            **case,
            rate_hz=spec.rate_hz if spec.rate_hz is not None else base.rate_hz,
            bus=BusConfig(base.bus.interface, base.bus.channel),  # a fresh virtual channel each
        )
    trajectory = (
        load_csv_trajectory(spec.trajectory, blend_s=spec.blend_s) if spec.trajectory else None
    )
    return LoopConfig(
        **case,
        profile=spec.profile,
        rate_hz=spec.rate_hz,
        duration_s=spec.duration_s,
        params_path=spec.params_path,
        blend_s=spec.blend_s,
        # a fresh in-process bus of its own: the same frames in the same order as python-can's
        # virtual bus, about 1.5x faster a case (hil/bus/lockstep_bus.py, make bench-loop)
        bus=BusConfig(LOCKSTEP_BUS),
        trajectory=trajectory,
        faults=dict(spec.faults) if spec.faults else None,
    )


def _rejections(stats: Mapping[str, Any]) -> int:
    """Frames the two nodes rejected (decoder rejections of both sides, unexpected ones)."""
    controller = sum(stats.get("controller_decoder_rejections", {}).values())
    return int(
        controller + stats.get("controller_unexpected", 0) + stats.get("emulator_rejections", 0)
    )


def _status(outcome: Outcome) -> str:
    if outcome.ok:
        return "ok"
    return "never_active" if outcome.never_active else "trip"


def empty_row(spec: CaseSpec) -> dict[str, Any]:
    """A row with every column of a case and nothing measured (NaN metrics)."""
    return {
        "case_id": spec.case_id,
        "status": "error",
        "trip_reason": "",
        "trip_cycle": -1,
        "trip_t_s": math.nan,
        "t_end_s": math.nan,
        "wall_s": math.nan,
        "sync_cycles": -1,
        "frames": -1,
        "frames_dropped": -1,
        "rejections": -1,
        **{row: math.nan for row in ROWS},
        "error": "",
    }


def run_case(
    spec: CaseSpec, *, record_path: Path | None = None, keep_log: bool = False
) -> CaseResult:
    """Run one case in lock-step; its row (and with ``keep_log`` its log and statistics)."""
    t0 = time.perf_counter()
    cfg = loop_config(spec, record_path=record_path)
    result = run_lockstep(cfg)
    stats = result.stats
    outcome = run_outcome(
        stats, period_s=result.profile.period_s, start_s=build_trajectory(cfg).start_s
    )
    log = result.log
    reached = len(log.t_s) > 0 and log.t_s[-1] >= spec.table2_from_s - 1e-12
    row = empty_row(spec)
    row.update(
        status=_status(outcome),
        trip_reason=outcome.reason or "",
        trip_cycle=-1 if outcome.cycle is None else outcome.cycle,
        trip_t_s=math.nan if outcome.t_s is None else outcome.t_s,
        t_end_s=float(log.t_s[-1]) if len(log.t_s) else math.nan,
        sync_cycles=int(stats["sync_cycles"]),
        frames=int(stats["frames_on_bus"]),
        frames_dropped=int(stats.get("frames_dropped", 0)),
        rejections=_rejections(stats),
    )
    if reached:
        row.update(log.table2(spec.table2_from_s))
    row["wall_s"] = time.perf_counter() - t0
    if keep_log:
        return CaseResult(row, log, stats, outcome)
    return CaseResult(row)


def run_case_row(spec: CaseSpec) -> dict[str, Any]:
    """The workers' task: the case's row; a case that raises is a row with ``status = "error"``
    and its traceback (the campaign goes on)."""
    t0 = time.perf_counter()
    try:
        return run_case(spec).row
    except Exception as exc:
        row = empty_row(spec)
        row["error"] = "".join(traceback.format_exception(exc))
        row["trip_reason"] = f"{type(exc).__name__}: {exc}"
        row["wall_s"] = time.perf_counter() - t0
        return row


def run_case_full(job: tuple[CaseSpec, Path | None]) -> CaseResult:
    """The workers' task for ``hil compare --beyond``: ``(spec, record_path)`` -> the row, the
    log, the statistics and the outcome."""
    spec, record_path = job
    return run_case(spec, record_path=record_path, keep_log=True)


def check_fault_plan(table: Mapping[str, Any]) -> None:
    """Refuse a bad ``[faults]`` table now (the emulator's schema; cycles are checked against a
    run's length when the run is configured)."""
    from hil.protocol.codec import Protocol
    from plant_emulator.faults import FaultPlan

    FaultPlan.from_config(dict(table), period_s=1.0, protocol=Protocol.load())
