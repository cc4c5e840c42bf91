"""A campaign's cases: every controller at every grid point, seeded copies, stable ids and seeds.

A case's id names its controller, its group (when the campaign has several), its grid values and
its seed index, e.g. ``fafs-cond20/rate_hz=500/noise=3/frame_loss=0.001/seed=2``: the same file
gives the same ids, and an id never depends on the other cases (adding an axis value or a
controller leaves the others' ids and seeds as they were). The part after the controller is the
case's *condition*; the case's seed is ``sha256(campaign seed, condition)`` (32 bits), so every
controller of a condition meets the same draws: the same random payload, the same noise, the
same lost frames, the same fault plan seed. Each random element has a seed of its own derived from
the case's seed and its name.

Seeded copies: a condition that draws random numbers (a random axis, noise > 0, frame loss > 0,
a fault plan) runs ``seeds`` times (``seed=0 .. seeds-1``); one that draws none runs once
(``seed=0``): its copies would be bit-identical.
"""

from __future__ import annotations

import hashlib
import itertools
import random
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.platform.params import MAX_SEED
from hil.runs.case import CaseSpec
from hil.schema import format_number
from hil.sweep.campaign import (
    AXES,
    MAX_CASES,
    NO_FAULT,
    PAPER,
    Axis,
    Campaign,
    ControllerEntry,
    Group,
    resolve,
)

AXIS_DEFAULTS: dict[str, Any] = {
    "payload": 0.0,
    "mismatch": 0.0,
    "noise": 0.0,
    "frame_loss": 0.0,
    "rate_hz": None,  # the profile's
    "fault": NO_FAULT,
    "fault_cycle": -1,  # the plan's own cycles
    "trajectory": PAPER,
}


@dataclass(frozen=True)
class Case:
    case_id: str
    condition: str
    group: str
    controller: str  # the campaign's name for it
    seed_index: int
    seed: int
    axes: Mapping[str, Any]  # every axis's value in this case (defaults where not varied)
    spec: CaseSpec


def derive_seed(*parts: object) -> int:
    """A 32-bit seed from ``parts`` (sha256 of their text, ``/``-joined)."""
    text = "/".join(str(p) for p in parts)
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], "big") % (MAX_SEED + 1)


def _text(value: object) -> str:
    if isinstance(value, float):
        return format_number(value)
    return str(value)


def _draw(axis: Axis, seed: int) -> Any:
    rng = random.Random(derive_seed(seed, "axis", axis.name))
    if axis.uniform is not None:
        lo, hi = axis.uniform
        return lo + (hi - lo) * rng.random()
    return axis.choice[rng.randrange(len(axis.choice))]


def _draws_random(values: Mapping[str, Any], group: Group) -> bool:
    return (
        any(a.random for a in group.axes)
        or values["noise"] > 0
        or values["frame_loss"] > 0
        or values["fault"] != NO_FAULT
    )


def _fault_table(campaign: Campaign, name: str, cycle: int, seed: int) -> dict[str, Any] | None:
    if name == NO_FAULT:
        return None
    plan = dict(campaign.faults[name])
    entries = [dict(e) for e in plan.get("fault", [])]
    if cycle >= 0:  # the axis moves every fault of the plan to start at ``cycle``
        for entry in entries:
            if "cycle" in entry:
                entry["cycle"] = cycle
            else:
                start = int(entry.get("from_cycle", 0))
                entry["from_cycle"] = cycle
                if "to_cycle" in entry:
                    entry["to_cycle"] = int(entry["to_cycle"]) - start + cycle
    plan["fault"] = entries
    plan["seed"] = derive_seed(seed, "faults")
    return plan


def _spec(
    campaign: Campaign,
    entry: ControllerEntry,
    case_id: str,
    values: Mapping[str, Any],
    seed: int,
    base_dir: Path | None,
) -> CaseSpec:
    trajectory = values["trajectory"]
    return CaseSpec(
        case_id=case_id,
        controller=entry.controller,
        settings=dict(entry.settings),
        duration_s=campaign.duration_s,
        profile=campaign.profile,
        rate_hz=values["rate_hz"],
        payload=values["payload"],
        mismatch=values["mismatch"],
        noise=values["noise"],
        noise_seed=derive_seed(seed, "noise"),
        frame_loss=values["frame_loss"],
        frame_loss_seed=derive_seed(seed, "frame_loss"),
        faults=_fault_table(campaign, values["fault"], values["fault_cycle"], seed),
        trajectory=None if trajectory == PAPER else str(resolve(trajectory, base_dir)),
        blend_s=campaign.blend_s,
        params_path=campaign.params,
        table2_from_s=campaign.table2_from_s,
    )


def _group_cases(
    campaign: Campaign, group: Group, prefix: str, base_dir: Path | None
) -> Iterator[Case]:
    grid = [a for a in group.axes if not a.random]
    drawn = [a for a in group.axes if a.random]
    for point in itertools.product(*(a.values for a in grid)):
        fixed = dict(zip((a.name for a in grid), point, strict=True))
        values = {**AXIS_DEFAULTS, **fixed}
        copies = campaign.seeds if _draws_random(values, group) else 1
        parts = [prefix] if prefix else []
        parts += [f"{name}={_text(v)}" for name, v in fixed.items()]
        for k in range(copies):
            condition = "/".join([*parts, f"seed={k}"])
            seed = derive_seed(campaign.seed, condition)
            case_values = {**values, **{a.name: _draw(a, seed) for a in drawn}}
            for name in group.controllers:
                case_id = f"{name}/{condition}"
                yield Case(
                    case_id,
                    condition,
                    group.name,
                    name,
                    k,
                    seed,
                    case_values,
                    _spec(
                        campaign, campaign.controllers[name], case_id, case_values, seed, base_dir
                    ),
                )


def expand(campaign: Campaign, base_dir: Path | None = None) -> list[Case]:
    """Every case of ``campaign``, in file order (groups, grid points, seeds, controllers)."""
    named = len(campaign.groups) > 1 or bool(campaign.groups[0].name)
    out: list[Case] = []
    for group in campaign.groups:
        for case in _group_cases(campaign, group, group.name if named else "", base_dir):
            out.append(case)
            if len(out) > MAX_CASES:
                raise ConfigError(
                    f"campaign '{campaign.source}': more than {MAX_CASES} cases (the limit): "
                    "fewer axis values or seeds"
                )
    return out


def axis_columns() -> tuple[str, ...]:
    return tuple(AXES)
