"""``hil compare --beyond``: the beyond-paper conditions as a small campaign on the sweep engine.

The campaign is ``hil/data/campaigns/beyond.toml`` (one group per condition: payload +50 %,
drive noise at the wire resolution, 1/1000 frame loss, the control rate of fafs and A-S). Its
cases start from the comparison's own configuration (``CaseSpec.base``: duration, profile,
parameter file, run configuration, bus) with each controller's ``--set`` settings, run on Dask
(:mod:`hil.sweep.engine`, ``jobs`` local workers) and come back with their logs, so that
:mod:`hil.runs.compare_report` writes the same ``DIR/beyond`` files as before. The seeds of the
noise and of the lost frames derive from the campaign seed and the case (:mod:`hil.sweep.cases`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from hil.platform.params import load_params
from hil.runs.case import run_case_full
from hil.runs.compare import Done, Scenario
from hil.runs.lockstep import LoopConfig
from hil.sweep.campaign import Campaign, ControllerEntry, load_campaign
from hil.sweep.cases import Case, expand

CAMPAIGN = Path(__file__).resolve().parents[1] / "data" / "campaigns" / "beyond.toml"
RATE_GROUP = "rate"


def scenarios(campaign: Campaign, base: LoopConfig) -> list[Scenario]:
    """The tables' titles and descriptions, from the campaign's groups."""
    params = load_params(base.params_path)
    m = params.platform_mass_kg
    values: dict[str, Any] = {
        g.name: (g.axes[0].values[0] if g.axes else None) for g in campaign.groups
    }
    out = []
    if "payload" in values:
        f = float(values["payload"])
        out.append(
            Scenario(
                "payload",
                f"payload +{f:.0%} of the platform mass, unknown to the controllers",
                f"The plant's platform is {m * (1 + f):.2f} kg instead of {m:.2f} kg (inertia "
                "scaled alike); every controller keeps its nominal configuration (PID's gravity "
                "preload, ccc's gains, A-S's initial estimate and model all assume "
                f"{m:.2f} kg or less).",
            )
        )
    if "noise" in values:
        k = float(values["noise"])
        out.append(
            Scenario(
                "noise",
                "drive measurement noise at the wire resolution",
                "Gaussian noise on every drive's reported position and velocity, standard "
                f"deviation {k * params.drive.position_resolution_m:g} m and "
                f"{k * params.drive.velocity_resolution_m_s:g} m/s (the resolution the wire "
                "carries), seeded from the campaign; then quantized as always.",
            )
        )
    if "loss" in values:
        p = float(values["loss"])
        out.append(
            Scenario(
                "loss",
                "one frame in a thousand lost on the bus",
                f"Every cyclic frame but SYNC is lost with probability {p:g} (seeded from the "
                "campaign): no node receives it. A lost FEEDBACK leaves its leg unit without a "
                "command that cycle (the drive holds its last one), a lost UNIT/COMMAND frame "
                "makes the drive hold and the neighbours use the exchange they hold.",
            )
        )
    return out


def _key(case: Case) -> str:
    if case.group == RATE_GROUP:
        return f"rate/{case.controller}@{case.axes['rate_hz']:g}Hz"
    return f"{case.group}/{case.controller}"


def beyond_cases(
    base: LoopConfig,
    controllers: Sequence[str],
    configs: Mapping[str, Mapping[str, object]],
    nominal_rate_hz: float,
    campaign_path: Path = CAMPAIGN,
) -> tuple[Campaign, list[Case]]:
    """The campaign's cases for this comparison: its controllers (the rate study always has fafs
    and A-S), their settings, the comparison's configuration as each case's base; the rate study
    without the nominal rate of a controller the comparison runs anyway."""
    campaign = load_campaign(campaign_path)
    entries = {
        name: ControllerEntry(name, e.controller, dict(configs.get(name, {})), e.description)
        for name, e in campaign.controllers.items()
    }
    campaign = dataclasses.replace(campaign, controllers=entries)
    out = []
    for case in expand(campaign):
        if case.group != RATE_GROUP and case.controller not in controllers:
            continue
        if (
            case.group == RATE_GROUP
            and math.isclose(case.axes["rate_hz"], nominal_rate_hz)
            and case.controller in controllers
        ):
            continue  # the nominal run is this one
        spec = dataclasses.replace(case.spec, base=base)
        out.append(dataclasses.replace(case, spec=spec))
    return campaign, out


def run_beyond(
    base: LoopConfig,
    *,
    controllers: Sequence[str],
    configs: Mapping[str, Mapping[str, object]],
    nominal_rate_hz: float,
    jobs: int,
    logs_dir: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[Scenario], dict[str, Done]]:
    """Run the beyond-paper campaign on a local Dask cluster of ``jobs`` workers; every run by
    its comparison key (:data:`hil.runs.compare.BeyondRunner`)."""
    from hil.sweep.engine import open_client, run_tasks

    campaign, cases = beyond_cases(base, controllers, configs, nominal_rate_hz)
    by_key = {_key(c): c for c in cases}
    jobs_list: list[tuple[str, Any]] = []
    for key, case in sorted(by_key.items(), key=lambda kv: kv[1].spec.controller != "as"):
        record = None if logs_dir is None else logs_dir / (key.replace("/", "-") + ".mcap")
        jobs_list.append((key, (case.spec, record)))
    done: dict[str, Done] = {}
    failures: list[tuple[str, BaseException]] = []

    def on_done(key: str, result: Any, exc: BaseException | None) -> None:
        if exc is not None:
            failures.append((key, exc))
            return
        done[key] = (result.log, result.stats, result.row["wall_s"], result.outcome)
        if progress is not None:
            outcome = result.outcome
            line = f"{key}: {result.row['wall_s']:.1f} s"
            progress(line + ("" if outcome.ok else f"; {outcome}"))

    with open_client(None, jobs) as client:
        run_tasks(client, run_case_full, jobs_list, on_done, prefix="beyond")
    if failures:
        key, exc = failures[0]
        raise exc
    return scenarios(campaign, base), done
