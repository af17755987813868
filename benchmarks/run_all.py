"""Run every benchmark in turn (on demand, never in CI); each prints a Markdown table and
writes it to benchmarks/results/<name>.md, then the README's figures are regenerated from
those pages (``scripts/readme_figures.py``).

    python benchmarks/run_all.py            # all, full size (an hour or more on 2 cores)
    python benchmarks/run_all.py --quick    # short versions where a benchmark has one
    python benchmarks/run_all.py bench_depth.py bench_real.py   # a subset
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCHMARKS = tuple(sorted(p.name for p in HERE.glob("bench_*.py")))
HAS_QUICK = {p.name for p in HERE.glob("bench_*.py") if "--quick" in p.read_text()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="short runs where supported")
    parser.add_argument("names", nargs="*", help="subset, e.g. bench_cpd.py")
    args = parser.parse_args()
    failed = []
    for name in args.names or BENCHMARKS:
        cmd = [sys.executable, str(HERE / name)]
        cmd += ["--quick"] if args.quick and name in HAS_QUICK else []
        print(f"\n=== {' '.join(cmd)}", flush=True)
        if subprocess.call(cmd) != 0:
            failed.append(name)
    subprocess.call([sys.executable, str(HERE.parent / "scripts" / "readme_figures.py")])
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
