"""What importing a module costs a process: wall seconds and resident memory (VmRSS) on top
of numpy, each module in a fresh interpreter, median of --repeat. For numba, also a first
call of a small @njit function (compiled, or loaded from NUMBA_CACHE_DIR once cached): what
a robot process would pay to run a compiled law. A module that is not installed is
reported so. Usage:

    python bench/bench_import_cost.py [--python PYTHON] [--repeat 5] MODULE [MODULE ...] \\
        [--out bench/results/import_cost.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from machine import machine_facts

PROBE = """
import importlib, json, sys, time
def rss():
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
import numpy as np
base = rss()
start = time.perf_counter()
try:
    module = importlib.import_module(sys.argv[1])
except ImportError:
    print(json.dumps({"installed": False})); sys.exit()
out = {"installed": True, "version": getattr(module, "__version__", "?"),
       "numpy_rss_mib": base, "import_s": time.perf_counter() - start,
       "import_extra_rss_mib": rss() - base}
if sys.argv[1] == "numba":
    @module.njit(cache=True)
    def pull(p, out):
        for i in range(p.shape[0]):
            sx = sy = 0.0
            for j in range(p.shape[0]):
                if i != j:
                    dx, dy = p[j, 0] - p[i, 0], p[j, 1] - p[i, 1]
                    s = np.sqrt(1.0 + 0.1 * (dx * dx + dy * dy))
                    sx += dx / s
                    sy += dy / s
            out[i, 0], out[i, 1] = sx, sy
    start = time.perf_counter()
    pull(np.zeros((4, 2)), np.zeros((4, 2)))
    out["first_call_s"] = time.perf_counter() - start
    out["first_call_extra_rss_mib"] = rss() - base
print(json.dumps(out))
"""


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("modules", nargs="+")
    parser.add_argument("--python", default=sys.executable,
                        help="the interpreter whose installed packages are measured")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--out", default="bench/results/import_cost.json")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        probe = Path(cache) / "probe.py"  # a file: numba caches only what has one
        probe.write_text(PROBE)
        for module in args.modules:
            runs = [json.loads(subprocess.check_output([args.python, str(probe), module],
                                                       env=env))
                    for _ in range(args.repeat)]
            if not runs[0]["installed"]:
                rows.append({"module": module, "installed": False})
                print(f"{module}: not installed for {args.python}")
                continue
            row = {"module": module, "version": runs[0]["version"], "runs": runs}
            for key in ("import_s", "import_extra_rss_mib", "first_call_s",
                        "first_call_extra_rss_mib"):
                if key in runs[0]:
                    # the first run compiles; the others load the cache
                    values = [r[key] for r in (runs[1:] if key == "first_call_s" else runs)]
                    row[key] = statistics.median(values)
            rows.append(row)
            print(f"{module} {row['version']}: " + ", ".join(
                f"{key} {row[key]:.2f}" for key in row if key.endswith(("_s", "_mib"))))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"machine": machine_facts(), "python": args.python,
                                          "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
