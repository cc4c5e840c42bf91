"""``plant-emulator``: the same as ``hil emulate`` (the six emulated drives as a process)."""

from __future__ import annotations

import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    from hil.cli import main as hil_main

    return hil_main(["emulate", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
