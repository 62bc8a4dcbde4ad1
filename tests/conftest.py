import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

# One BLAS thread per test process, set before numpy loads OpenBLAS (and inherited by pytest-xdist's
# workers, which already use every core): OpenBLAS's threads on our small matrices only cost, and
# with two workers on two cores they spin against each other (a scipy solve_bvp test took 27 s
# there; alone 4.1 s, and 2.4 s with one BLAS thread).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
sys.path.insert(0, str(Path(__file__).parent))
# Compiled flow maps go to a private cache so tests never depend on what a previous run left.  It is
# made once per run: pytest-xdist's workers inherit it from the process that starts them, so a
# library is compiled once and shared (a concurrent compile of the same one is safe: the library is
# renamed into place whole).  Tests that need a cache of their own set CASBVP_CACHE themselves.
if "CASBVP_CACHE" not in os.environ:
    os.environ["CASBVP_CACHE"] = tempfile.mkdtemp(prefix="casbvp-test-cache-")
    atexit.register(shutil.rmtree, os.environ["CASBVP_CACHE"], ignore_errors=True)
