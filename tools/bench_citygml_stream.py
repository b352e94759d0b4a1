#!/usr/bin/env python
"""Streaming benchmark of the CityGML reader: peak RSS when reading a ~200 MB synthetic CityGML file.

The synthetic file replicates the cityObjectMembers of a real tile (default: the NRW LoD2 tile of
../shared/data) N times, each copy with unique gml:ids and xlink:hrefs (suffix `_cK`) and shifted by K km in
x, until the requested size is reached. Each measurement runs `read_citygml` in a fresh child process and
reports its own peak RSS (`resource.getrusage(RUSAGE_SELF).ru_maxrss`, Linux: KiB) at its end.

    .venv/bin/python tools/bench_citygml_stream.py [--size-mb 200] [--source FILE] [--json OUT.json]

Prints a table (file size, buildings, polygons, read time, peak RSS) for the original tile, the synthetic file
parsed only (`scan_citygml`: the streaming XML pass) and read into a BuildingModel (`read_citygml`), and writes
the numbers as JSON. The synthetic file is written to a temporary folder and deleted.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_SOURCE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "citygml" / \
    "LoD2_32_327_5727_1_NW.gml"

_CHILD = r"""
import json, resource, sys, time
from georef_fg.io.citygml import read_citygml, scan_citygml
t0 = time.perf_counter()
if sys.argv[2] == "scan":   # parse only: raw polygons in the project CRS, no facades/mesh
    s = scan_citygml(sys.argv[1])
    nb, npart, npoly = len(s.buildings), s.n_building_parts, len(s.polygons)
else:
    m = read_citygml(sys.argv[1])
    nb, npart, npoly = m.n_buildings, m.n_building_parts, len(m.facades)
dt = time.perf_counter() - t0
print(json.dumps({"buildings": nb, "building_parts": npart, "polygons": npoly,
                  "read_s": dt, "self_maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def make_synthetic(source: Path, out: Path, size_mb: float) -> int:
    """Write `out` with the members of `source` replicated until >= size_mb MB; returns the number of copies."""
    text = source.read_text(encoding="utf-8")
    i0 = text.index("<core:cityObjectMember") if "<core:cityObjectMember" in text else text.index("<cityObjectMember")
    i1 = text.rindex("</core:CityModel>") if "</core:CityModel>" in text else text.rindex("</CityModel>")
    head, body, tail = text[:i0], text[i0:i1], text[i1:]
    id_re = re.compile(r'(gml:id="|xlink:href="#)([^"]+)"')
    # shift x coordinates of posLists by K * 1000 m so that copies do not overlap (3D coordinates)
    pos_re = re.compile(r"(<gml:posList[^>]*>)([^<]+)(</gml:posList>)")

    def shift_pos(m: re.Match, dx: float) -> str:
        v = m.group(2).split()
        for j in range(0, len(v) - 2, 3):
            v[j] = f"{float(v[j]) + dx:.3f}"
        return m.group(1) + " ".join(v) + m.group(3)

    target = size_mb * 1e6
    n = 0
    with open(out, "w", encoding="utf-8") as fh:
        fh.write(head)
        written = len(head.encode())
        while written < target:
            k = n
            copy = id_re.sub(lambda m: f'{m.group(1)}{m.group(2)}_c{k}"', body)
            if k:
                copy = pos_re.sub(lambda m: shift_pos(m, 1000.0 * k), copy)
            fh.write(copy)
            written += len(copy.encode())
            n += 1
        fh.write(tail)
    return n


def measure(path: Path, mode: str = "read") -> dict:
    """Read (mode "read": read_citygml, "scan": scan_citygml only) `path` in a child process; peak RSS of that
    child (MiB, ru_maxrss of the child itself) and its report."""
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", _CHILD, str(path), mode], capture_output=True, text=True,
                         env={**os.environ, "PROJ_NETWORK": "OFF"})
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"reader failed on {path}:\n{res.stderr}")
    info = json.loads(res.stdout.strip().splitlines()[-1])
    info["child_wall_s"] = wall
    info["peak_rss_mb"] = info.pop("self_maxrss_mb")   # measured at the end of the child = its peak
    info["mode"] = mode
    info["file_mb"] = path.stat().st_size / 1e6
    return info


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size-mb", type=float, default=200.0)
    ap.add_argument("--source", type=Path, default=DEFAULT_SOURCE)
    ap.add_argument("--json", type=Path, default=Path("bench_citygml_stream.json"))
    ap.add_argument("--keep", type=Path, default=None, help="keep the synthetic file at this path")
    a = ap.parse_args(argv)
    if not a.source.is_file():
        print(f"error: {a.source}: no such file (give --source)", file=sys.stderr)
        return 1
    rows = []
    rows.append({"file": a.source.name, **measure(a.source)})
    with tempfile.TemporaryDirectory() as tmp:
        synth = a.keep or Path(tmp) / "synthetic.gml"
        t0 = time.perf_counter()
        copies = make_synthetic(a.source, synth, a.size_mb)
        t_make = time.perf_counter() - t0
        rows.append({"file": f"synthetic ({copies} copies), parse", **measure(synth, "scan")})
        rows.append({"file": f"synthetic ({copies} copies)", **measure(synth)})
    print(f"{'file':40s} {'MB':>8s} {'buildings':>9s} {'polygons':>9s} {'read s':>8s} {'peak RSS MiB':>12s}")
    for r in rows:
        print(f"{r['file']:40s} {r['file_mb']:8.1f} {r['buildings']:9d} {r['polygons']:9d} {r['read_s']:8.1f} "
              f"{r['peak_rss_mb']:12.0f}")
    ok = rows[-1]["peak_rss_mb"] < 1024
    print(f"synthetic file written in {t_make:.1f} s; peak RSS {'<' if ok else '>='} 1 GiB")
    a.json.write_text(json.dumps({"rows": rows, "copies": copies, "make_s": t_make, "under_1GiB": ok}, indent=2))
    print(f"numbers written to {a.json}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
