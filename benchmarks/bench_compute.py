"""Benchmark 'compute' of relnav (see relnav.bench.compute).  Usage: python benchmarks/bench_compute.py [--quick] [--out DIR]"""

import argparse
from pathlib import Path

from relnav.bench import compute

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="out/bench")
    a = ap.parse_args()
    compute.run(a.quick, Path(a.out))
