"""Compile (or load from numba's cache) every compiled function of the driving world.

numba compiles on first use and caches the machine code beside the sources
(``app/driving/compiled/__pycache__``). The first compile takes about a minute on a busy 2-core
machine; ``make run`` and ``make test`` call this once so that no participant request, and no
test with a timeout, pays it (``app.driving.warm``). Usage:
``.venv/bin/python scripts/warm_numba.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.driving.warm import warm_up  # noqa: E402
from app.study.learning import posterior  # noqa: E402


def main() -> None:
    """Call every compiled entry point once (``app.driving.warm.warm_up``)."""
    print(f"numba functions ready in {warm_up():.1f} s")
    posterior.warm_up()  # and the SMC update's (app.core.proposals, app.core.support)


if __name__ == "__main__":
    main()
