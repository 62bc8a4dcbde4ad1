"""The child process of one :func:`casbvp.compare` run.

``python -m casbvp._comparison_worker REQUEST RESULT``: reads the request (plain data: problem file,
BVP values, method, options, comparison grid), solves, and writes the result (plain data and numpy
arrays) with this process's peak resident memory.  The result file appears only when complete, so
the parent can tell an answer from a process that died.
"""

from __future__ import annotations

import pickle
import sys


def main(argv: list[str]) -> int:
    request_path, result_path = argv
    with open(request_path, "rb") as handle:
        request = pickle.load(handle)
    from casbvp.comparison import _peak_rss_mb, run_request

    result = run_request(request)
    result["peak_rss_mb"] = _peak_rss_mb()
    from casbvp._atomic import write_atomically

    def dump(partial):
        with open(partial, "wb") as handle:
            pickle.dump(result, handle, protocol=pickle.HIGHEST_PROTOCOL)

    write_atomically({result_path: dump})
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
