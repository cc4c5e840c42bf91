"""What a lock-step run derives from its configuration, identically in every process: the
validated profile, protocol and parameter files, the trajectory (:class:`RunSetup`,
:func:`prepare`), and the participants built from it (plant, emulator, controller, fault plan).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.controllers.base import MODEL_PARAMS_KEY, is_model_based, make_leg_units
from hil.errors import HilError
from hil.node.controller_node import ControllerNode, CycleHook
from hil.node.joint_trajectory import JointTrajectory
from hil.node.joint_window import JointWindow
from hil.node.trajectory import WorkspaceTrajectory, paper_trajectory
from hil.platform.errors import ParameterError
from hil.platform.kinematics import Kinematics
from hil.platform.params import (
    PlatformParams,
    default_params_path,
    params_from_dict,
    read_params_file,
)
from hil.protocol.codec import Protocol
from hil.protocol.profiles import Profile
from hil.protocol.schedule import heartbeat_due
from hil.runs.run_config import check_loop_config
from plant_emulator.drive import DrivenPlant
from plant_emulator.faults import FaultPlan
from plant_emulator.node import EmulatorNode, TruthHook
from plant_emulator.plant import Plant

if TYPE_CHECKING:
    from hil.runs.lockstep import LoopConfig


def build_trajectory(cfg: LoopConfig) -> WorkspaceTrajectory:
    return cfg.trajectory if cfg.trajectory is not None else paper_trajectory(blend_s=cfg.blend_s)


@dataclass(frozen=True)
class RunSetup:
    """Everything a participant derives from the configuration, identically in every process."""

    profile: Profile
    protocol: Protocol
    params: PlatformParams
    workspace: WorkspaceTrajectory
    desired: JointWindow  # the joint trajectory by step, evaluated in blocks (bounded memory)
    start_pose: np.ndarray
    plant_params: PlatformParams | None = None  # None: the plant is ``params`` too

    @property
    def period_s(self) -> float:
        return self.profile.period_s

    @property
    def cycles(self) -> int:
        return len(self.desired)


def overridden_params(path: str | Path | None, overrides: Mapping[str, object]) -> PlatformParams:
    """The parameter file at ``path`` (None: the shipped one) with dotted-key ``overrides``,
    validated like any parameter file; a key that is not in the file is refused."""
    source = Path(path) if path is not None else default_params_path()
    data = read_params_file(source)
    for key, value in overrides.items():
        *tables, leaf = key.split(".")
        node: Any = data
        for name in tables:
            node = node.get(name) if isinstance(node, dict) else None
        if not isinstance(node, dict) or leaf not in node:
            raise ParameterError(f"plant override '{key}': value {value!r} names no parameter")
        node[leaf] = value
    label = ", ".join(f"{k}={v}" for k, v in overrides.items())
    return params_from_dict(data, source=f"{source} with plant overrides {label}")


def prepare(cfg: LoopConfig) -> RunSetup:
    """Validate the configuration (bus budget included) and derive the run's fixed data."""
    checked = check_loop_config(cfg)
    profile, protocol, params = checked.profile, checked.protocol, checked.params
    workspace = build_trajectory(cfg)
    kinematics = Kinematics(params.base_joints_m, params.top_joints_m)
    joint = JointTrajectory(workspace, kinematics)
    steps = joint.step_count(profile.period_s, workspace.start_s + cfg.duration_s)
    desired = JointWindow(joint, profile.period_s, steps)
    desired.check_stroke((params.stroke_min_m, params.stroke_max_m))
    if isinstance(cfg.log_max_rows, bool) or not isinstance(cfg.log_max_rows, int):
        raise HilError(f"log_max_rows: value {cfg.log_max_rows!r} must be an integer >= 1")
    if cfg.log_max_rows < 1:
        raise HilError(f"log_max_rows: value {cfg.log_max_rows!r} is below the limit 1")
    start = workspace.sample(workspace.start_s)[0] if cfg.initial_pose is None else cfg.initial_pose
    plant_params = checked.plant_params
    return RunSetup(
        profile,
        protocol,
        params,
        workspace,
        desired,
        np.asarray(start, dtype=float),
        plant_params,
    )


def make_driven_plant(setup: RunSetup, cfg: LoopConfig) -> DrivenPlant:
    params = setup.plant_params if setup.plant_params is not None else setup.params
    plant = Plant(params, substeps=cfg.substeps)
    plant.set_state(setup.start_pose)
    return DrivenPlant(plant)


def make_fault_plan(setup: RunSetup, cfg: LoopConfig) -> FaultPlan | None:
    """The run's [faults] table as a seeded plan (None: no faults configured)."""
    if not cfg.faults:
        return None
    return FaultPlan.from_config(cfg.faults, period_s=setup.period_s, protocol=setup.protocol)


def make_emulator(
    setup: RunSetup,
    driven: DrivenPlant,
    *,
    on_truth: TruthHook | None = None,
    faults: FaultPlan | None = None,
) -> EmulatorNode:
    """The six drives (the caller attaches the bus, wrapped by ``faults.wrap`` if any)."""
    profile = setup.profile
    return EmulatorNode(
        driven,
        None,  # type: ignore[arg-type]
        setup.protocol,
        fd=profile.fd,
        period_s=setup.period_s,
        on_truth=on_truth,
        heartbeat_due=lambda leg, cycle: heartbeat_due(profile, leg, cycle),
        feedback_filter=None if faults is None else faults.feedback_filter,
        on_cycle=None if faults is None else faults.on_cycle,
    )


def make_controller(
    setup: RunSetup,
    cfg: LoopConfig,
    *,
    legs: Sequence[int] = (1, 2, 3, 4, 5, 6),
    sync_master: bool = True,
    on_command: CycleHook | None = None,
) -> ControllerNode:
    """The leg units ``legs`` of controller ``cfg.controller`` (the caller attaches the bus)."""
    config = dict(cfg.controller_config)
    if is_model_based(cfg.controller) and cfg.params_path is not None:
        config.setdefault(MODEL_PARAMS_KEY, str(cfg.params_path))  # the controller's model
    units = make_leg_units(cfg.controller, config, period_s=setup.period_s)
    params = setup.params
    return ControllerNode(
        {leg: units[leg - 1] for leg in legs},
        setup.desired,
        None,  # type: ignore[arg-type]
        setup.protocol,
        fd=setup.profile.fd,
        period_s=setup.period_s,
        force_limit_n=params.drive.force_limit_n,
        sync_master=sync_master,
        on_command=on_command,
        stroke_m=(params.stroke_min_m, params.stroke_max_m),
        monitor=cfg.monitor,
        safe_stop=cfg.safe_stop,
        stop_at_end=cfg.stop_at_end,
    )
