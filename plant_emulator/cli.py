"""``plant-emulator``: ``hil emulate`` as its own program (the six emulated drives as a
process), with its own name and only the emulator's options."""

from __future__ import annotations

import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    from hil.cli import main as hil_main

    return hil_main(argv, program="emulate")


if __name__ == "__main__":
    sys.exit(main())
