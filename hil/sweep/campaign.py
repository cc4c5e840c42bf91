"""A campaign file (TOML): controllers with their settings, axes, seeds, metrics; validated whole.

::

    [campaign]
    name = "paper-ordering"
    seed = 20261215          # every case's seed derives from it and the case's id
    seeds = 3                # seeded copies of every condition that draws random numbers
    duration_s = 6.0
    metrics = ["X", "dq1", "eps1"]   # Table 2 rows kept (default: all 18)

    [controllers.fafs-cond20]        # a name of the campaign's own
    controller = "fafs"              # the registry's law
    settings = { K_G = 3600.0, D_G_0 = 1000.0 }

    [axes]                           # grid values, or seeded draws
    payload = { uniform = [0.0, 0.5] }
    noise = [0, 1, 3]
    rate_hz = [1000, 500, 250]

    [[group]]                        # instead of [axes]: several sub-grids (each its axes)
    name = "loss"
    controllers = ["fafs-cond20"]    # default: every controller
    axes = { frame_loss = [0.001] }

    [faults.drop-fb2]                # named fault plans, for the axis ``fault``
    fault = [{ kind = "drop", messages = ["FEEDBACK_FD_2"], from_cycle = 100, to_cycle = 119 }]

    [quick]                          # `hil sweep --quick`: these replace the file's values
    seeds = 1
    axes = { rate_hz = [1000] }

    [report]
    pairs = [["fafs-cond20", "as-exact"]]   # "at or below" tables of report.md
    heatmap = ["rate_hz", "noise"]          # the trip-rate heatmap's two axes

Every refusal is one :class:`~hil.errors.ConfigError` naming the file, the field (dotted path),
the value and the limit, as for every configuration (:mod:`hil.schema`). The controllers'
settings are checked by their laws, the fault plans by the emulator's schema (through
:mod:`hil.runs.case`), before any case runs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.analysis.metrics import ROWS
from hil.config_file import read_toml
from hil.errors import ConfigError
from hil.platform.params import MAX_SEED
from hil.protocol.profiles import RANGES as PROFILE_RANGES
from hil.schema import MAX_DURATION_S, MAX_RUN_CYCLES, Field, fail, show, validate

MAX_SEEDS = 1000
MAX_VALUES = 1000
"""Most values of one grid axis (and most seeds)."""
MAX_CASES = 100_000
"""Most cases of one campaign (a day of the 2-core machine at its fastest)."""
NO_FAULT = "none"
PAPER = "paper"

AXES: dict[str, Field] = {
    "payload": Field(
        float, minimum=0.0, maximum=2.0, doc="extra platform mass, fraction of its own (plant)"
    ),
    "mismatch": Field(
        float,
        minimum=-0.9,
        maximum=2.0,
        doc="the plant's leg bodies' masses and inertias x (1 + value), against the models",
    ),
    "noise": Field(
        float, minimum=0.0, maximum=1000.0, doc="drive measurement noise, x the wire resolution"
    ),
    "frame_loss": Field(
        float, minimum=0.0, maximum=0.5, doc="probability that a cyclic frame is lost"
    ),
    "rate_hz": PROFILE_RANGES["cycle.rate_hz"],
    "fault": Field(str, doc=f"a [faults.NAME] plan, or {NO_FAULT!r}"),
    "fault_cycle": Field(
        int, minimum=0, maximum=MAX_RUN_CYCLES, doc="SYNC cycle at which the fault acts"
    ),
    "trajectory": Field(str, doc=f"{PAPER!r} or a trajectory CSV (relative to the file)"),
}
"""The axes a campaign may vary, in the order of a case's id."""
RANDOM_KINDS = ("uniform", "choice")

CAMPAIGN: dict[str, Field] = {
    "name": Field(str, doc="the campaign's name"),
    "description": Field(str, default="", doc="one paragraph"),
    "seed": Field(int, minimum=0, maximum=MAX_SEED, doc="campaign seed"),
    "seeds": Field(int, default=1, minimum=1, maximum=MAX_SEEDS, doc="copies per random condition"),
    "duration_s": Field(
        float, default=6.0, minimum=0.0, maximum=MAX_DURATION_S, exclusive_minimum=True
    ),
    "profile": Field(str, default="fd-1M-8M", doc="bus profile (name or path)"),
    "blend_s": Field(float, default=0.05, minimum=0.0, maximum=10.0, doc="corner blend, s"),
    "table2_from_s": Field(
        float, default=1.0, minimum=0.0, maximum=MAX_DURATION_S, doc="metrics over t >= this"
    ),
    "params": Field(str, default="", doc="platform parameter file (default: the shipped one)"),
    "metrics": Field(list, default=list(ROWS), maxlen=len(ROWS), doc="Table 2 rows kept"),
}
CONTROLLER: dict[str, Field] = {
    "controller": Field(str, doc="the law (fafs, as, ccc, pid)"),
    "description": Field(str, default="", doc="what this entry is"),
}
TOP = ("campaign", "controllers", "axes", "group", "faults", "quick", "report")
QUICK = ("seeds", "duration_s", "table2_from_s", "controllers", "axes")


@dataclass(frozen=True)
class Axis:
    """One axis of a group: grid ``values``, or a seeded draw (``uniform`` bounds or ``choice``)."""

    name: str
    values: tuple[Any, ...] = ()
    uniform: tuple[float, float] | None = None
    choice: tuple[Any, ...] = ()

    @property
    def random(self) -> bool:
        return self.uniform is not None or bool(self.choice)


@dataclass(frozen=True)
class ControllerEntry:
    name: str
    controller: str
    settings: Mapping[str, object] = field(default_factory=dict)
    description: str = ""


@dataclass(frozen=True)
class Group:
    name: str
    controllers: tuple[str, ...]
    axes: tuple[Axis, ...]


@dataclass(frozen=True)
class Campaign:
    name: str
    seed: int
    seeds: int
    duration_s: float
    profile: str
    blend_s: float
    table2_from_s: float
    params: str | None
    metrics: tuple[str, ...]
    controllers: Mapping[str, ControllerEntry]
    groups: tuple[Group, ...]
    faults: Mapping[str, Mapping[str, Any]]
    pairs: tuple[tuple[str, str], ...] = ()
    heatmap: tuple[str, str] | None = None
    description: str = ""
    source: str = ""
    quick: bool = False


def _err(source: str, message: str) -> ConfigError:
    return ConfigError(f"campaign '{source}': {message}")


def _table(value: object, name: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise fail(name, value, "must be a table")
    return value


def _axis(name: str, raw: object, where: str) -> Axis:
    spec = AXES.get(name)
    if spec is None:
        raise fail(where, raw, f"is not a known axis (allowed: {', '.join(AXES)})")
    if isinstance(raw, Mapping):
        keys = list(raw)
        if len(keys) != 1 or keys[0] not in RANDOM_KINDS:
            raise fail(
                where, raw, "must be a list of values or {uniform = [lo, hi]} or {choice = [...]}"
            )
        kind = keys[0]
        values = raw[kind]
        if not isinstance(values, list) or not values:
            raise fail(f"{where}.{kind}", values, "must be a non-empty list")
        if kind == "uniform":
            if spec.kind is not float or len(values) != 2:
                raise fail(f"{where}.uniform", values, "must be [lo, hi] of a numeric axis")
            lo, hi = (spec.check(f"{where}.uniform[{i}]", v) for i, v in enumerate(values))
            if not lo <= hi:
                raise fail(f"{where}.uniform", values, "must have lo <= hi")
            return Axis(name, uniform=(lo, hi))
        checked = tuple(spec.check(f"{where}.choice[{i}]", v) for i, v in enumerate(values))
        return Axis(name, choice=checked)
    values = raw if isinstance(raw, list) else [raw]
    if not values:
        raise fail(where, raw, "must name at least one value")
    if len(values) > MAX_VALUES:
        raise fail(where, f"<{len(values)} values>", f"has more than {MAX_VALUES}")
    checked = tuple(spec.check(f"{where}[{i}]", v) for i, v in enumerate(values))
    if len(set(checked)) != len(checked):
        raise fail(where, raw, "names a value twice")
    return Axis(name, values=checked)


def _axes(raw: object, where: str) -> tuple[Axis, ...]:
    table = _table(raw, where)
    by_name = {name: _axis(name, value, f"{where}.{name}") for name, value in table.items()}
    return tuple(by_name[name] for name in AXES if name in by_name)  # the ids' order


def _apply_quick(data: dict[str, Any]) -> dict[str, Any]:
    quick = _table(data.get("quick", {}), "quick")
    for key in quick:
        if key not in QUICK:
            raise fail(
                f"quick.{key}", quick[key], f"is not a known key (allowed: {', '.join(QUICK)})"
            )
    out = dict(data)
    camp = dict(_table(out.get("campaign", {}), "campaign"))
    for key in ("seeds", "duration_s", "table2_from_s"):
        if key in quick:
            camp[key] = quick[key]
    out["campaign"] = camp
    if "controllers" in quick:
        names = quick["controllers"]
        known = _table(out.get("controllers", {}), "controllers")
        if not isinstance(names, list) or not names:
            raise fail("quick.controllers", names, "must be a non-empty list of controller names")
        for name in names:
            if name not in known:
                raise fail(
                    "quick.controllers", name, f"is not in [controllers] ({', '.join(known)})"
                )
        out["controllers"] = {name: known[name] for name in names}
        if "group" in out:
            out["group"] = [
                {**g, "controllers": [c for c in g.get("controllers", names) if c in names]}
                for g in out["group"]
                if isinstance(g, Mapping)
            ]
    if "axes" in quick:
        replace = _table(quick["axes"], "quick.axes")
        if "group" in out:
            out["group"] = [
                {**g, "axes": {**_table(g.get("axes", {}), "group.axes"), **replace}}
                for g in out["group"]
                if isinstance(g, Mapping)
            ]
        else:
            out["axes"] = {**_table(out.get("axes", {}), "axes"), **replace}
    return out


def parse_campaign(
    data: Mapping[str, Any], source: str = "<campaign>", *, quick: bool = False
) -> Campaign:
    """A campaign from its parsed TOML; ``quick``: with its ``[quick]`` values."""
    try:
        return _parse(dict(data), source, quick)
    except ConfigError as exc:
        raise _err(source, str(exc)) from None


def _parse(data: dict[str, Any], source: str, quick: bool) -> Campaign:
    for key in data:
        if key not in TOP:
            raise fail(key, data[key], f"is not a known table (allowed: {', '.join(TOP)})")
    if quick:
        if "quick" not in data:
            raise fail("quick", None, "is missing: --quick needs the file's [quick] table")
        data = _apply_quick(data)
    camp = validate(_table(data.get("campaign", {}), "campaign"), CAMPAIGN, "campaign.")
    for i, metric in enumerate(camp["metrics"]):
        if metric not in ROWS:
            raise fail(
                f"campaign.metrics[{i}]", metric, f"is not a Table 2 row ({', '.join(ROWS)})"
            )
    controllers = _controllers(data.get("controllers"))
    faults = {
        name: dict(_table(plan, f"faults.{name}"))
        for name, plan in _table(data.get("faults", {}), "faults").items()
    }
    groups = _groups(data, controllers)
    for group in groups:
        for axis in group.axes:
            _check_axis_names(axis, group.name, faults)
    pairs, heatmap = _report(data.get("report", {}), controllers)
    return Campaign(
        name=camp["name"],
        seed=camp["seed"],
        seeds=camp["seeds"],
        duration_s=camp["duration_s"],
        profile=camp["profile"],
        blend_s=camp["blend_s"],
        table2_from_s=camp["table2_from_s"],
        params=camp["params"] or None,
        metrics=tuple(camp["metrics"]),
        controllers=controllers,
        groups=groups,
        faults=faults,
        pairs=pairs,
        heatmap=heatmap,
        description=camp["description"],
        source=source,
        quick=quick,
    )


def _controllers(raw: object) -> dict[str, ControllerEntry]:
    from hil.controllers.base import controller_names

    table = _table(raw if raw is not None else {}, "controllers")
    if not table:
        raise fail("controllers", raw, "must name at least one controller ([controllers.NAME])")
    known = controller_names()
    out: dict[str, ControllerEntry] = {}
    for name, entry in table.items():
        where = f"controllers.{name}"
        if not name or "/" in name or name != name.strip():
            raise fail(where, name, "must be a name without '/' or spaces at its ends")
        entry = dict(_table(entry, where))
        settings = _table(entry.pop("settings", {}), f"{where}.settings")
        checked = validate(entry, CONTROLLER, f"{where}.")
        if checked["controller"] not in known:
            raise fail(f"{where}.controller", checked["controller"], f"is not one of {list(known)}")
        out[name] = ControllerEntry(
            name, checked["controller"], dict(settings), checked["description"]
        )
    return out


def _groups(
    data: Mapping[str, Any], controllers: Mapping[str, ControllerEntry]
) -> tuple[Group, ...]:
    if "group" in data and "axes" in data:
        raise fail(
            "axes", data["axes"], "and [[group]] exclude each other (put the axes in each group)"
        )
    if "group" not in data:
        return (Group("", tuple(controllers), _axes(data.get("axes", {}), "axes")),)
    raw = data["group"]
    if not isinstance(raw, list) or not raw:
        raise fail("group", raw, "must be a non-empty array of tables ([[group]])")
    groups: list[Group] = []
    for i, g in enumerate(raw):
        where = f"group[{i}]"
        g = _table(g, where)
        for key in g:
            if key not in ("name", "controllers", "axes"):
                raise fail(
                    f"{where}.{key}",
                    g[key],
                    "is not a known key (allowed: axes, controllers, name)",
                )
        name = g.get("name")
        if not isinstance(name, str) or not name or "/" in name or "=" in name:
            raise fail(f"{where}.name", name, "must be a name without '/' or '='")
        if name in {x.name for x in groups}:
            raise fail(f"{where}.name", name, "names a group twice")
        names = g.get("controllers", list(controllers))
        if not isinstance(names, list):
            raise fail(f"{where}.controllers", names, "must be a list of controller names")
        for c in names:
            if c not in controllers:
                raise fail(
                    f"{where}.controllers", c, f"is not in [controllers] ({', '.join(controllers)})"
                )
        groups.append(Group(name, tuple(names), _axes(g.get("axes", {}), f"{where}.axes")))
    return tuple(groups)


def _check_axis_names(axis: Axis, group: str, faults: Mapping[str, Any]) -> None:
    if axis.name != "fault":
        return
    for value in (*axis.values, *axis.choice):
        if value != NO_FAULT and value not in faults:
            where = f"group {group!r} axes.fault" if group else "axes.fault"
            raise fail(
                where, value, f"names no [faults.NAME] plan (plans: {', '.join(faults) or 'none'})"
            )


def _report(
    raw: object, controllers: Mapping[str, ControllerEntry]
) -> tuple[tuple[tuple[str, str], ...], tuple[str, str] | None]:
    table = _table(raw, "report")
    for key in table:
        if key not in ("pairs", "heatmap"):
            raise fail(f"report.{key}", table[key], "is not a known key (allowed: heatmap, pairs)")
    pairs = table.get("pairs", [])
    if not isinstance(pairs, list):
        raise fail("report.pairs", pairs, "must be a list of [A, B] controller names")
    out: list[tuple[str, str]] = []
    for i, pair in enumerate(pairs):
        if not isinstance(pair, list) or len(pair) != 2 or any(p not in controllers for p in pair):
            raise fail(f"report.pairs[{i}]", pair, f"must be [A, B] of {', '.join(controllers)}")
        out.append((pair[0], pair[1]))
    heatmap = table.get("heatmap")
    if heatmap is not None and (
        not isinstance(heatmap, list) or len(heatmap) != 2 or any(a not in AXES for a in heatmap)
    ):
        raise fail("report.heatmap", heatmap, f"must be two axes of {', '.join(AXES)}")
    return tuple(out), (tuple(heatmap) if heatmap else None)  # type: ignore[return-value]


def load_campaign(path: str | Path, *, quick: bool = False) -> Campaign:
    """Read and validate a campaign file (the controllers' settings and fault plans too)."""
    source = str(path)
    data = read_toml(path, "campaign")
    campaign = parse_campaign(data, source, quick=quick)
    check_campaign(campaign, Path(path).parent)
    return campaign


def check_campaign(campaign: Campaign, base_dir: Path | None = None) -> None:
    """The checks that need the laws and the emulator's schemas: each controller's settings, each
    fault plan, each trajectory file."""
    from hil.controllers.base import make_leg_units
    from hil.runs.case import check_fault_plan

    source = campaign.source
    for entry in campaign.controllers.values():
        try:
            make_leg_units(entry.controller, dict(entry.settings), period_s=1e-3)
        except ConfigError as exc:
            raise _err(source, f"controllers.{entry.name}.settings: {exc}") from None
    for name, plan in campaign.faults.items():
        try:
            check_fault_plan(plan)
        except ConfigError as exc:
            raise _err(source, f"faults.{name}: {exc}") from None
    for group in campaign.groups:
        for axis in group.axes:
            if axis.name == "trajectory":
                for value in (*axis.values, *axis.choice):
                    if value != PAPER and not resolve(value, base_dir).is_file():
                        raise _err(
                            source,
                            f"axes.trajectory: value {show(value)} is no file (or {PAPER!r})",
                        )


def resolve(path: str, base_dir: Path | None) -> Path:
    p = Path(path)
    return p if p.is_absolute() or base_dir is None else base_dir / p


def pair_names(pairs: Sequence[tuple[str, str]]) -> list[str]:
    return [f"{a} vs {b}" for a, b in pairs]
