"""All relnav benchmarks (what `relnav bench` runs).  Usage: python benchmarks/run_all.py [--quick] [--out DIR]
[--only NAME ...]"""

import argparse

from relnav.bench import NAMES, run_all

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="out/bench")
    ap.add_argument("--only", nargs="+", choices=NAMES)
    a = ap.parse_args()
    run_all(a.quick, a.out, a.only)
