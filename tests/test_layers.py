"""The layering rule (README "Layout"): the controller side never imports the emulator, and the
emulator imports only the shared layers of ``hil`` (the platform model and the wire contract).

Both checks run in a fresh interpreter, so what earlier tests imported does not hide an import.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CONTROLLER_SIDE = (
    "hil.node.controller_node",
    "hil.controllers",
    "hil.controllers.base",
    "hil.controllers.fafs",
    "hil.controllers.pid",
    "hil.controllers.ccc",
    "hil.controllers.regressor",
    "hil.controllers.adaptive_sync",
    "hil.node.trajectory",
    "hil.node.joint_window",
    "hil.node.monitor",
    "hil.node.lifecycle",
    "hil.node.safe_stop",
    "hil.node.transmit",
    "hil.platform",
    "hil.platform.params",
    "hil.platform.kinematics",
    "hil.platform.dynamics",
    "hil.platform.errors",
    "hil.protocol.codec",
    "hil.protocol.contract",
    "hil.protocol.cia402",
    "hil.protocol.profiles",
)

# What of hil the emulator may import: the platform model, the wire contract and the shared
# utilities they are built on.
EMULATOR_MAY_IMPORT = (
    "hil.platform",
    "hil.protocol",
    "hil.schema",
    "hil.errors",
    "hil.config_file",
    "hil.bounded_log",
    "hil.mf4_deferred",  # imported by hil/__init__.py, before python-can
)

_WITHOUT_EMULATOR = """
import importlib, sys

class NoEmulator:
    def find_spec(self, name, path=None, target=None):
        if name == "plant_emulator" or name.startswith("plant_emulator."):
            raise ImportError(f"plant_emulator is not installed (layering test): {name}")
        return None

sys.meta_path.insert(0, NoEmulator())
for name in MODULES:
    importlib.import_module(name)

# What is cheap to build without the emulator: the platform, its models, every law's units.
import numpy as np
from hil.controllers import controller_names, make_leg_units
from hil.platform.dynamics import Dynamics
from hil.platform.kinematics import Kinematics
from hil.platform.params import load_params
from hil.node.trajectory import paper_trajectory

params = load_params()
kin = Kinematics(params.base_joints_m, params.top_joints_m)
home = np.asarray(params.home_pose, dtype=float)
lengths = kin.inverse(home)
terms = Dynamics(params).terms(home, np.zeros(6))
assert terms.mass.shape == (6, 6)
paper_trajectory()
built = controller_names()
for name in built:
    assert len(make_leg_units(name)) == 6
assert not [m for m in sys.modules if m.split(".")[0] == "plant_emulator"]
print("ok", len(lengths), ",".join(built))
"""


def _run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )


def test_controller_side_imports_and_builds_without_the_emulator() -> None:
    done = _run(f"MODULES = {CONTROLLER_SIDE!r}\n" + _WITHOUT_EMULATOR)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.startswith("ok 6 "), done.stdout
    assert "fafs" in done.stdout


def test_the_finder_does_block_the_emulator() -> None:
    """The check above can fail: a module that imports the emulator is refused by it."""
    done = _run("MODULES = ('plant_emulator.plant',)\n" + _WITHOUT_EMULATOR)
    assert done.returncode != 0
    assert "plant_emulator is not installed (layering test)" in done.stderr


def _allowed(module: str) -> bool:
    """``hil`` itself (the package, imported on the way to any of its modules) or a module of
    one of the shared layers."""
    if module == "hil":
        return True
    return any(module == layer or module.startswith(layer + ".") for layer in EMULATOR_MAY_IMPORT)


def test_emulator_loads_only_the_shared_layers_of_hil() -> None:
    modules = sorted(
        "plant_emulator" if p.stem == "__init__" else f"plant_emulator.{p.stem}"
        for p in (ROOT / "plant_emulator").glob("*.py")
    )
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        "print('\\n'.join(m for m in sys.modules if m == 'hil' or m.startswith('hil.')))\n"
    )
    done = _run(code)
    assert done.returncode == 0, done.stderr[-2000:]
    loaded = done.stdout.split()
    assert "hil.platform.params" in loaded
    assert [m for m in loaded if not _allowed(m)] == []


def _imports(path: Path) -> set[str]:
    """Every module ``path`` names in an import statement (top level or local, also under
    ``TYPE_CHECKING``): what the file would pull in on some path through it."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_emulator_sources_name_only_the_shared_layers_of_hil() -> None:
    """Also the local imports a plain import would not run. ``plant_emulator/cli.py`` is the
    one composing entry point: ``plant-emulator`` is ``hil emulate`` under its own name."""
    bad = {}
    for path in sorted((ROOT / "plant_emulator").glob("*.py")):
        if path.name == "cli.py":
            continue
        names = {n for n in _imports(path) if n.split(".")[0] == "hil" and not _allowed(n)}
        if names:
            bad[path.name] = sorted(names)
    assert bad == {}


# The wings of hil/ that compose both sides: only these (and the command line) may name the
# emulator (README "Layout").
COMPOSING = ("hil/runs/", "hil/cli/")


def _hil_sources() -> list[Path]:
    return sorted(p for p in (ROOT / "hil").rglob("*.py") if "__pycache__" not in p.parts)


def test_controller_sources_never_name_the_emulator() -> None:
    """Local and ``TYPE_CHECKING`` imports too, in every module of ``hil`` outside the
    composing wings: node, controllers, platform, protocol, bus, logs, analysis and the shared
    modules."""
    bad = {}
    for path in _hil_sources():
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith(COMPOSING):
            continue
        names = sorted(n for n in _imports(path) if n.split(".")[0] == "plant_emulator")
        if names:
            bad[rel] = names
    assert bad == {}
    # The rule covers the controller node and every law: a moved file cannot fall outside it.
    checked = {p.relative_to(ROOT).as_posix() for p in _hil_sources()}
    assert "hil/node/controller_node.py" in checked
    assert "hil/controllers/fafs.py" in checked


def test_the_composing_wings_are_the_ones_that_name_the_emulator() -> None:
    """The exemption is not wider than needed: the lock-step runner does import the emulator
    (otherwise the rule above would pass on an empty exemption list by luck)."""
    runs = {
        p.relative_to(ROOT).as_posix()
        for p in _hil_sources()
        if p.relative_to(ROOT).as_posix().startswith(COMPOSING)
        and any(n.split(".")[0] == "plant_emulator" for n in _imports(p))
    }
    assert "hil/runs/lockstep.py" in runs


def _runtime_imports(path: Path) -> set[str]:
    """The modules ``path`` imports when run: every import statement except those under
    ``if TYPE_CHECKING:`` (annotations only), local imports included."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    skipped: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skipped.update(id(inner) for stmt in node.body for inner in ast.walk(stmt))
    names: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def test_protocol_has_no_import_cycle() -> None:
    """``hil/protocol/`` imports in one order (names, layout -> contract_check -> codec ->
    contract ...): a depth-first search of its import graph finds no module twice on a path."""
    modules = {
        f"hil.protocol.{p.stem}": p
        for p in (ROOT / "hil" / "protocol").glob("*.py")
        if p.stem != "__init__"
    }
    graph = {name: _runtime_imports(path) & modules.keys() for name, path in modules.items()}
    assert "hil.protocol.contract_check" in graph["hil.protocol.codec"]

    def cycle_from(node: str, path: tuple[str, ...]) -> tuple[str, ...] | None:
        if node in path:
            return (*path[path.index(node) :], node)
        for nxt in sorted(graph[node]):
            found = cycle_from(nxt, (*path, node))
            if found:
                return found
        return None

    cycles = [c for name in sorted(graph) if (c := cycle_from(name, ()))]
    assert cycles == []
