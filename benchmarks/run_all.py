"""Run every benchmark in turn (on demand, never in CI); each prints a Markdown table and
writes it to benchmarks/results/<name>.md.

    python benchmarks/run_all.py            # all, full size
    python benchmarks/run_all.py --quick    # short versions where a benchmark has one
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCHMARKS = (
    "bench_cpd.py",
    "bench_shape_space.py",
    "bench_features.py",
    "bench_inference.py",
    "bench_load.py",
    "bench_retry.py",
)
HAS_QUICK = {"bench_features.py", "bench_inference.py", "bench_load.py"}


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
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
