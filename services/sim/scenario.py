"""`slipgrip demo` and `slipgrip scenario`: runs on the simulated rig.

Until the simulated rig lands, ``demo`` prints the rendered loading sequence
(services.sim.loading); ``scenario`` is not available yet.
"""

from __future__ import annotations

import sys


def main(argv: list[str]) -> int:
    if argv and argv[0] == "demo":
        from services.sim.loading import print_loading_table

        print_loading_table()
        return 0
    print("slipgrip scenario: the simulated rig is not built yet (issue 6)", file=sys.stderr)
    return 2
