"""Compile (or load from numba's cache) every compiled function: the driving world's, the
query selection's pair path and the SMC update's kernels.

numba compiles on first use and caches the machine code beside the sources
(``app/driving/compiled/__pycache__``, ``app/core/__pycache__``). The first compile takes
about a minute on a busy 2-core machine; ``make run`` and ``make test`` call this once so that
no participant request, and no test with a timeout, pays it (``app.driving.warm``). Usage:
``.venv/bin/python scripts/warm_numba.py``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.core.pair_kernel import warm_up as warm_selection_kernel  # noqa: E402
from app.driving.warm import warm_up  # noqa: E402
from app.study.learning import posterior  # noqa: E402


def main() -> None:
    """Call every compiled entry point once (``app.driving.warm.warm_up``, the query
    selection's compiled pair path, ``app.core.pair_kernel.warm_up``, and the SMC update's,
    ``app.study.learning.posterior.warm_up``)."""
    t0 = time.perf_counter()
    warm_selection_kernel()
    posterior.warm_up()
    print(f"numba functions ready in {warm_up() + time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
