"""Benchmark 'accuracy' of relnav (see relnav.bench.accuracy).  Usage: python benchmarks/bench_accuracy.py [--quick] [--out DIR]"""

import argparse
from pathlib import Path

from relnav.bench import accuracy

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="out/bench")
    a = ap.parse_args()
    accuracy.run(a.quick, Path(a.out))
