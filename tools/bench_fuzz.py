"""Run the reader fuzz suite with more examples and print what the readers did with the mutated files.

    .venv/bin/python tools/bench_fuzz.py [--scale 10] [--strict] [-k EXPR]

--scale multiplies every test's max_examples (GEOREF_FG_FUZZ_SCALE); --strict makes registered known bugs
fail again (GEOREF_FG_FUZZ_STRICT=1). Prints the wall time and, per reader, how many mutated inputs were
read, rejected with each kind of GeorefError, or hit a known bug.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = ["tests/test_fuzz_readers.py", "tests/test_fuzz_dataset.py"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--strict", action="store_true")
    ap.add_argument("-k", default=None, help="pytest -k expression")
    ap.add_argument("--top", type=int, default=6, help="error kinds shown per reader")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        stats = Path(tmp) / "stats.json"
        env = {**os.environ, "GEOREF_FG_FUZZ_SCALE": str(args.scale), "GEOREF_FG_FUZZ_STATS": str(stats),
               "PROJ_NETWORK": "OFF"}
        if args.strict:
            env["GEOREF_FG_FUZZ_STRICT"] = "1"
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *TESTS]
        if args.k:
            cmd += ["-k", args.k]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        tail = [ln for ln in proc.stdout.splitlines() if ln.strip()][-15:]
        data = json.loads(stats.read_text()) if stats.is_file() else {}
    print("\n".join(tail))
    print(f"\nscale {args.scale:g}: wall time {wall:.1f} s, pytest exit code {proc.returncode}\n")
    for reader in sorted(data):
        c = data[reader]
        total = sum(c.values())
        known = sum(v for k, v in c.items() if k.startswith("KNOWN BUG"))
        print(f"{reader}: {total} calls, read {c.get('read', 0)}, known bugs {known}, "
              f"rejected {total - c.get('read', 0) - known}")
        for k, v in sorted(((k, v) for k, v in c.items() if k != "read"), key=lambda kv: -kv[1])[:args.top]:
            print(f"    {v:5d}  {k}")
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
