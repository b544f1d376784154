"""Compile every CUDA kernel of the library ahead of time (Warp's NVRTC path, no GPU needed) and time it.

Runs the plan of sdt6d_warp._aot (every kernel module and every factory-made kernel instance the
library creates) and prints one line per (unit, architecture) with its compile time, then the
totals; exit status 1 when a unit fails or the plan finds a problem. tests/test_cuda_compile.py
runs the same plan in CI.

    python benchmarks/measure_cuda_compile.py [--full] [--workers N] [--only NAME]
"""
from __future__ import annotations

import argparse
import os
import time

from sdt6d_warp import _aot


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--full", action="store_true", help="every factory instance on every arch with cuBLASDx")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--only", default=None, help="compile only units whose name contains this")
    args = p.parse_args(argv)
    pl = _aot.plan(full=args.full or os.environ.get("SDT6D_AOT_FULL") == "1")
    for msg in pl.problems:
        print("PROBLEM", msg)
    units = [u for u in pl.units if args.only is None or args.only in u.name]
    t0 = time.perf_counter()
    res = _aot.compile_all(units, args.workers)
    for (name, arch), (sec, err) in sorted(res.items()):
        print(f"{'FAIL' if err else 'ok  '} {name} sm_{arch} {sec:.2f} s" + (f"\n{err}" if err else ""))
    print(f"{len(res)} compiles, {sum(s for s, _ in res.values()):.1f} s of compile time, "
          f"{time.perf_counter() - t0:.1f} s wall")
    return 1 if pl.problems or any(e for _, e in res.values()) else 0


if __name__ == "__main__":
    raise SystemExit(main())
