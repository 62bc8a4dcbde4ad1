import os
import sys
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
sys.path.insert(0, str(Path(__file__).parent))
# Compiled flow maps go to a private cache so tests never depend on what a previous run left.
os.environ.setdefault("CASBVP_CACHE", tempfile.mkdtemp(prefix="casbvp-test-cache-"))
