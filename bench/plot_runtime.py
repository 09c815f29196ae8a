"""The runtime figure of the README from bench/results/runtime.json.

Usage: python bench/plot_runtime.py [bench/results/runtime.json] [docs/runtime_scaling.png]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from zformation.analysis.plots import plot_runtime


def main() -> None:
    source = Path(sys.argv[1] if len(sys.argv) > 1 else "bench/results/runtime.json")
    out = sys.argv[2] if len(sys.argv) > 2 else "docs/runtime_scaling.png"
    data = json.loads(source.read_text())
    m = data["machine"]
    title = (f"Runtime on {m['cores']} cores ({m['cpu']}, Python {m['python']}, {m['date']}): "
             f"current code against the baseline, same run")
    print(plot_runtime(data["rows"], out, title))


if __name__ == "__main__":
    main()
