"""The batch simulation's three paths, timed on one config (issue 19: "no worse than
before"): vectorised, per-robot (local=True: the cores on the memory bus since 9be69e7),
and per-robot over impaired links (what every delay/loss sweep runs). Medians of 3 runs of
30 s of simulated time, as JSON; run it with each checkout's interpreter, alternating, for
a side-by-side:

    .venv/bin/python bench/bench_batch_paths.py configs/paper_fig5.toml
"""

import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from zformation.config import load_config
from zformation.sim.batch import run_batch

CASES = {"vectorised": ([], False), "per-robot (local)": ([], True),
         "per-robot (impaired)": (["links.loss=0.1", 'links.delay="50ms"'], False)}


def main() -> None:
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, (sets, local) in CASES.items():
            config = load_config(sys.argv[1], ["scenario.duration=30", *sets])
            seconds = []
            for i in range(3):
                t0 = time.perf_counter()
                run_batch(config, Path(tmp) / f"r{i}.mcap", local=local)
                seconds.append(time.perf_counter() - t0)
            median = statistics.median(seconds)
            out[name] = {"ticks_per_s": config.ticks / median, "median_s": median}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
