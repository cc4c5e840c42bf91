"""python-can imports asammdf on every ``import can`` (``can.io.mf4``, for its MF4 reader and
writer), and asammdf imports pandas: where asammdf is installed, that adds about 0.4 s to every
process start on this machine when idle and over 2 s under load (``python -c "import can"``,
measured with and without it), and an order of magnitude more in the emulated microVM of the
SocketCAN tier. Only ``hil replay`` with an ``.mf4`` file needs it.

So :mod:`hil` imports ``can`` with asammdf hidden (:func:`can_without_mf4`, used once in
``hil/__init__.py``, and only when ``can`` is not imported yet), and MF4 support is loaded the
first time a log is read or written as MF4 (:func:`load_mf4`: it imports asammdf and reloads
``can.io.mf4``, which fills python-can's own module with it; classes defined from it before,
such as :class:`hil.logs.mf4_trc.Mf4Writer`, look its names up there and work from then on).
asammdf is hidden only while ``hil`` imports ``can``: any other import of it, before or after,
is untouched.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.abc
import sys
from collections.abc import Iterator
from importlib.machinery import ModuleSpec
from typing import Any

HIDDEN = "asammdf"


class _HideAsammdf(importlib.abc.MetaPathFinder):
    """Refuse asammdf (python-can catches the ImportError and leaves MF4 off)."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> ModuleSpec | None:
        if name == HIDDEN or name.startswith(HIDDEN + "."):
            raise ImportError(f"{name} deferred by hil (hil.mf4_deferred)")
        return None


@contextlib.contextmanager
def can_without_mf4() -> Iterator[None]:
    """Within: a first ``import can`` finds no asammdf. Nothing changes if ``can`` is already
    imported (its MF4 support is whatever it found)."""
    if "can" in sys.modules:
        yield
        return
    finder = _HideAsammdf()
    sys.meta_path.insert(0, finder)
    try:
        yield
    finally:
        sys.meta_path.remove(finder)


def load_mf4() -> bool:
    """python-can's MF4 support, loaded now if it was deferred; False when asammdf is not
    installed."""
    import can.io.mf4 as mf4

    if getattr(mf4, "asammdf", None) is None:
        try:
            importlib.import_module(HIDDEN)
        except ImportError:
            return False
        importlib.reload(mf4)
    return getattr(mf4, "asammdf", None) is not None
