"""Fuzzing the readers (issue 8 item 5): mutated real files are read or rejected with a GeorefError.

Seeds: the real public files of the `data_dir` fixture (cropped where a full read is slow: 3 buildings of the
NRW CityGML tile, 4 buildings of the Zurich CityJSON, a 40 x 40 window of the Slovenian GeoTIFF, 1500
points of the Autzen LAZ, all written with the files' own headers/CRS), and small trajectory, TUM and XYZ
files generated here. Mutations: truncation, byte flips, deleted/duplicated slices, numbers swapped for text,
NaN, inf, huge or negative values, dropped/duplicated lines and (XML/JSON) dropped, duplicated or corrupted
elements. Property: the reader returns a sane result (finite coordinates, strictly increasing times) or
raises a `GeorefError` that names its source; any other exception, a hang beyond the hard per-example
deadline (SIGALRM) or a crash fails.

Bounded and reproducible for CI: derandomized hypothesis, no example database, `max_examples` per test
(scaled by $GEOREF_FG_FUZZ_SCALE, default 1, for longer local runs; $GEOREF_FG_FUZZ_RANDOM=1 explores new
examples; tools/bench_fuzz.py runs it and tabulates the outcomes).
"""
from __future__ import annotations

import copy
import json
from collections import Counter, defaultdict
import os
import re
import signal
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from georef_fg.errors import GeorefError

os.environ.setdefault("PROJ_NETWORK", "OFF")

SCALE = float(os.environ.get("GEOREF_FG_FUZZ_SCALE", "1"))
DEADLINE_S = 15.0  # hard per-example limit (shared 2-core CI machine); a read of a seed takes < 1 s


def fuzz_settings(n: int) -> settings:
    """n examples (x SCALE), derandomized (CI) unless $GEOREF_FG_FUZZ_RANDOM=1 (exploration runs)."""
    return settings(max_examples=max(1, int(n * SCALE)), derandomize=os.environ.get("GEOREF_FG_FUZZ_RANDOM") != "1",
                    database=None, deadline=None,
                    print_blob=False,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much])


# ---------------------------------------------------------------------------------------------------------
# the property
# ---------------------------------------------------------------------------------------------------------
class ReaderHang(Exception):
    """Raised by the SIGALRM handler when a reader exceeds DEADLINE_S."""


@contextmanager
def hard_deadline(seconds: float):
    def handler(signum, frame):  # noqa: ARG001
        raise ReaderHang(f"reader did not return within {seconds:g} s")

    old = signal.signal(signal.SIGALRM, handler)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _chain(exc: BaseException):
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__


def read_or_reject(fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
    """fn(*args) must return or raise a GeorefError with a source and a message; returns the result/None."""
    name = getattr(fn, "__name__", "reader")
    try:
        with hard_deadline(DEADLINE_S):
            res = fn(*args, **kw)
        STATS[name]["read"] += 1
        return res
    except ReaderHang:
        raise
    except GeorefError as e:
        hang = [c for c in _chain(e) if isinstance(c, ReaderHang)]
        assert not hang, f"reader hung (then wrapped the timeout into {type(e).__name__})"
        assert e.source, f"{type(e).__name__} without source: {e}"
        assert e.message, f"{type(e).__name__} without message"
        shape = re.sub(r"\d[\d.]*", "N", e.message)[:60]
        STATS[name][f"{type(e).__name__}: {shape}"] += 1
        return None
    except Exception as e:  # noqa: BLE001 - tolerated only when it is a registered known bug
        bug = known_bug(e)
        if bug is None or STRICT:
            raise
        STATS[name][f"KNOWN BUG {bug}"] += 1
        return None


#: Bugs found by this fuzzing in files the fuzzing developer may not edit (owner still working), each with a
#: minimal reproducer in tests/test_fuzz_regressions.py (xfail strict: it starts failing once fixed, then
#: delete both entries). Tolerated here so that the fuzzing keeps exploring past them;
#: GEOREF_FG_FUZZ_STRICT=1 tolerates nothing.
#: id -> (exception type name, file of the innermost georef_fg frame, function of that frame)
#: or (for a wrong result) -> ("BadResult", tag of the BadResult, "")
KNOWN_BUGS: dict[str, tuple[str, str, str]] = {}
STRICT = os.environ.get("GEOREF_FG_FUZZ_STRICT") == "1"


def known_bug(exc: BaseException) -> str | None:
    import traceback

    frames = [f for f in traceback.extract_tb(exc.__traceback__) if "/georef_fg/" in f.filename.replace("\\", "/")]
    if not frames:
        return None
    last = frames[-1]
    where = "georef_fg/" + last.filename.replace("\\", "/").split("/georef_fg/", 1)[1]
    for bug, (etype, file, func) in KNOWN_BUGS.items():
        if type(exc).__name__ == etype and where == file and last.name == func:
            return bug
    return None


#: outcome counts per reader ("read" or the error's class and message shape); written to the JSON file
#: named by $GEOREF_FG_FUZZ_STATS at the end of the module (tools/bench_fuzz.py)
STATS: dict[str, Counter] = defaultdict(Counter)


@pytest.fixture(scope="module", autouse=True)
def _write_stats():
    yield
    out = os.environ.get("GEOREF_FG_FUZZ_STATS")
    if out:
        old = json.loads(Path(out).read_text()) if Path(out).is_file() else {}
        for k, c in STATS.items():
            merged = Counter(old.get(k, {}))
            merged.update(c)
            old[k] = dict(merged)
        Path(out).write_text(json.dumps(old, indent=1, sort_keys=True))
    STATS.clear()  # the dataset module shares this dict


_WORKER = r"""
import importlib, json, os, sys, traceback
proto = os.fdopen(os.dup(1), "w")
os.dup2(2, 1)  # anything the readers print goes to stderr, stdout carries only the protocol
sys.path.insert(0, sys.argv[1])
import test_fuzz_readers as T
for line in sys.stdin:
    req = json.loads(line)
    try:
        mod, name = req["func"].split(":")
        res = T.read_or_reject(getattr(importlib.import_module(mod), name), req["path"], **req["kwargs"])
        if req["check"]:
            getattr(T, req["check"])(res)
        out = {"ok": True, "stats": {k: dict(v) for k, v in T.STATS.items()}}
        T.STATS.clear()
    except BaseException:
        out = {"ok": False, "detail": traceback.format_exc()[-20000:]}
    proto.write(json.dumps(out) + "\n")
    proto.flush()
"""


class NativeWorker:
    """A separate interpreter that runs readers backed by native code (lazrs, GDAL/libtiff): an abort or a
    segfault there fails the example (and the worker is restarted) instead of killing the test session.
    (Not os.fork: lazrs' rayon thread pool in a forked child deadlocks.)"""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.proc = None
        self.n = 0

    def _start(self) -> None:
        import subprocess
        import sys

        self.n += 1
        self.err = open(self.log_dir / f"worker_{self.n}.stderr", "w+b")
        self.proc = subprocess.Popen([sys.executable, "-c", _WORKER, str(Path(__file__).parent)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.err,
                                     env={**os.environ, "PROJ_NETWORK": "OFF"})

    def _stderr_tail(self) -> str:
        self.err.flush()
        self.err.seek(0)
        return self.err.read()[-3000:].decode(errors="replace")

    def _kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.proc = None

    def call(self, func: str, path: Path, check: str | None = None, **kwargs: Any) -> None:
        """func "module:name"; check: name of a _check_* function of this module applied to the result."""
        import select

        if self.proc is None or self.proc.poll() is not None:
            self._start()
        req = json.dumps({"func": func, "path": str(path), "check": check, "kwargs": kwargs})
        self.proc.stdin.write(req.encode() + b"\n")
        self.proc.stdin.flush()
        ready = select.select([self.proc.stdout], [], [], DEADLINE_S + 60.0)[0]  # + interpreter start
        if not ready:
            self._kill()
            pytest.fail(f"{func}: reader hung (worker killed)")
        line = self.proc.stdout.readline()
        if not line:
            rc = self.proc.wait()
            tail = self._stderr_tail()
            self.proc = None
            what = f"signal {signal.Signals(-rc).name}" if rc < 0 else f"exit code {rc}"
            pytest.fail(f"{func}: reader crashed the process ({what}); stderr tail:\n{tail}")
        out = json.loads(line)
        for k, c in out.get("stats", {}).items():
            STATS[k].update(c)
        assert out["ok"], f"{func}: reader raised a non-GeorefError (or gave a bad result):\n{out['detail']}"

    def close(self) -> None:
        if self.proc is not None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=10)
            except Exception:  # noqa: BLE001
                self._kill()


def count_chunks(path: Path) -> int:
    from georef_fg.io.scans import iter_scan_chunks

    return sum(len(c) for c in iter_scan_chunks(path, 500))


@pytest.fixture(scope="module")
def native(tmp_path_factory):
    w = NativeWorker(tmp_path_factory.mktemp("worker"))
    yield w
    w.close()


# ---------------------------------------------------------------------------------------------------------
# byte / text mutations
# ---------------------------------------------------------------------------------------------------------
_NUM = re.compile(rb"(?<![A-Za-z_#])[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")
BAD_NUMBERS = [b"nan", b"NaN", b"inf", b"-inf", b"Infinity", b"1e309", b"-1e309", b"abc", b"", b"0", b"-0",
               b"1e-320", b"99999999999999999999", b"-1", b"-99999", b"4294967296", b"1,5", b"0x10", b"\xff\xfe",
               b"1 2", b"--1"]


@st.composite
def _position(draw, n: int, lo: int = 0) -> int:
    """A byte position >= lo, biased towards lo (magic numbers, headers, IFDs, VLRs)."""
    if n - lo <= 1:
        return max(min(lo, n - 1), 0)
    return draw(st.one_of(st.integers(lo, min(n - 1, lo + 600)), st.integers(lo, n - 1)))


@st.composite
def mutate_bytes(draw, seed: bytes, text: bool, max_ops: int = 3, lo: int = 0) -> bytes:
    """1..max_ops mutations; lo: first byte that may change (e.g. the start of a LAZ point stream)."""
    b = bytearray(seed)
    ops = ["truncate", "flip", "delete", "duplicate", "insert"]
    if text:
        ops += ["number", "number", "number", "line_drop", "line_dup", "line_swap"]
    for op in draw(st.lists(st.sampled_from(ops), min_size=1, max_size=max_ops)):
        n = len(b)
        if n == 0:
            break
        if op == "truncate":
            b = b[:draw(_position(n, lo))]
        elif op == "flip":
            for _ in range(draw(st.integers(1, 4))):
                b[draw(_position(n, lo))] ^= draw(st.integers(1, 255))
        elif op == "delete":
            a = draw(_position(n, lo))
            del b[a:a + draw(st.integers(1, 200))]
        elif op == "duplicate":
            a = draw(_position(n, lo))
            chunk = b[a:a + draw(st.integers(1, 400))]
            b[a:a] = chunk
        elif op == "insert":
            a = draw(_position(n, lo))
            b[a:a] = draw(st.binary(min_size=1, max_size=16))
        elif op == "number":
            spans = [m.span() for m in _NUM.finditer(bytes(b))]
            if spans:
                s, e = spans[draw(st.integers(0, len(spans) - 1))]
                b[s:e] = draw(st.sampled_from(BAD_NUMBERS))
        else:
            lines = bytes(b).split(b"\n")
            i = draw(st.integers(0, len(lines) - 1))
            if op == "line_drop":
                del lines[i]
            elif op == "line_dup":
                lines.insert(i, lines[i])
            else:
                j = draw(st.integers(0, len(lines) - 1))
                lines[i], lines[j] = lines[j], lines[i]
            b = bytearray(b"\n".join(lines))
    return bytes(b)


# ---------------------------------------------------------------------------------------------------------
# XML (CityGML) structural mutations
# ---------------------------------------------------------------------------------------------------------
BAD_TEXT = ["", "abc", "nan nan nan", "inf 0 0", "1e309 1 2", "1 2", "1 2 3 4", "-1", "0", "1,5 2 3",
            "NaN NaN NaN NaN NaN NaN NaN NaN NaN", "99999999999999999999 0 0 1 0 0 1 1 0 99999999999999999999 0 0"]
BAD_ATTR = ["", "EPSG:0", "urn:ogc:def:crs:EPSG::999999", "2", "abc", "#does-not-exist", "0", "-3", "EPSG:4326",
            "http://example.com/other.gml#x"]


@st.composite
def mutate_xml(draw, seed: bytes) -> bytes:
    from lxml import etree

    root = etree.fromstring(seed)
    elements = [el for el in root.iter() if isinstance(el.tag, str)][1:]
    for op in draw(st.lists(st.sampled_from(["drop", "dup", "text", "attr"]), min_size=1, max_size=3)):
        el = elements[draw(st.integers(0, len(elements) - 1))]
        parent = el.getparent()
        if parent is None:
            continue
        if op == "drop":
            parent.remove(el)
        elif op == "dup":  # also duplicates gml:ids
            parent.insert(parent.index(el) + 1, copy.deepcopy(el))
        elif op == "text":
            el.text = draw(st.sampled_from(BAD_TEXT))
        else:
            keys = list(el.attrib)
            if keys:
                el.set(draw(st.sampled_from(keys)), draw(st.sampled_from(BAD_ATTR)))
    return etree.tostring(root, xml_declaration=True, encoding="UTF-8")


# ---------------------------------------------------------------------------------------------------------
# JSON (CityJSON) structural mutations
# ---------------------------------------------------------------------------------------------------------
BAD_VALUES: list[Any] = [None, "x", -1, 0, 10**12, 1e308, float("nan"), float("inf"), [], {}, [[[]]], True,
                         [-5], [1.5, 2.5], "2.0", {"type": "Building"}]


def _paths(doc: Any, prefix: tuple = ()) -> list[tuple]:
    out = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.append(prefix + (k,))
            out += _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out.append(prefix + (i,))
            out += _paths(v, prefix + (i,))
    return out


def _resolve(doc: Any, path: tuple) -> tuple[Any, Any] | None:
    node = doc
    for k in path[:-1]:
        try:
            node = node[k]
        except (KeyError, IndexError, TypeError):
            return None
    try:
        node[path[-1]]
    except (KeyError, IndexError, TypeError):
        return None
    return node, path[-1]


@st.composite
def mutate_json(draw, seed_doc: dict, paths_by_region: dict[str, list[tuple]]) -> bytes:
    doc = copy.deepcopy(seed_doc)
    regions = sorted(r for r, p in paths_by_region.items() if p)
    for op in draw(st.lists(st.sampled_from(["delete", "replace", "replace", "dup_object"]), min_size=1,
                            max_size=3)):
        if op == "dup_object":
            objs = doc.get("CityObjects")
            if isinstance(objs, dict) and objs:
                key = draw(st.sampled_from(sorted(objs)))
                objs[key + "_copy"] = copy.deepcopy(objs[key])
            continue
        paths = paths_by_region[draw(st.sampled_from(regions))]
        hit = _resolve(doc, paths[draw(st.integers(0, len(paths) - 1))])
        if hit is None:
            continue
        node, key = hit
        if op == "delete":
            del node[key]
        else:
            node[key] = copy.deepcopy(draw(st.sampled_from(BAD_VALUES)))
    return json.dumps(doc).encode()  # NaN/inf become the NaN/Infinity tokens Python's json accepts


def _json_regions(doc: dict) -> dict[str, list[tuple]]:
    paths = _paths(doc)
    regions: dict[str, list[tuple]] = {"vertices": [], "geometry": [], "objects": [], "top": []}
    for p in paths:
        if p[0] == "vertices":
            regions["vertices"].append(p)
        elif p[0] == "CityObjects" and len(p) > 2 and p[2] == "geometry":
            regions["geometry"].append(p)
        elif p[0] == "CityObjects":
            regions["objects"].append(p)
        else:
            regions["top"].append(p)
    return regions


# ---------------------------------------------------------------------------------------------------------
# seed files
# ---------------------------------------------------------------------------------------------------------
class Seeds(dict):
    """A dict of seeds whose repr stays short in hypothesis' failure reports."""

    def __repr__(self) -> str:
        return f"<seeds {', '.join(f'{k}: {len(v) if isinstance(v, bytes) else type(v).__name__}' for k, v in self.items())}>"


class _ShortPath(type(Path())):
    def __repr__(self) -> str:
        return "<fuzz tmp dir>"


class Seed(bytes):
    def __repr__(self) -> str:
        return f"<seed file, {len(self)} bytes>"

@pytest.fixture(scope="session")
def fuzz_dir(tmp_path_factory) -> Path:
    return _ShortPath(tmp_path_factory.mktemp("fuzz"))


@pytest.fixture(scope="session")
def nrw_crop(data_dir) -> bytes:
    """The first 3 buildings of the NRW LoD2 tile (CityGML 1.0, xlink solids), a well-formed document."""
    text = (data_dir / "citygml" / "LoD2_32_327_5727_1_NW.gml").read_bytes()
    starts = [m.start() for m in re.finditer(rb"  <core:cityObjectMember>", text)]
    return Seed(text[:starts[3]] + b"</core:CityModel>\n")


@pytest.fixture(scope="session")
def lod3_seed(data_dir) -> bytes:
    return Seed((data_dir / "citygml" / "ingolstadt_lod3_4018155_v2.xml").read_bytes())


def _reindex(b: Any, m: dict[int, int]) -> Any:
    return [_reindex(x, m) for x in b] if isinstance(b, list) else m[b]


def _vertex_ids(b: Any, out: set) -> None:
    if isinstance(b, list):
        for x in b:
            _vertex_ids(x, out)
    else:
        out.add(b)


@pytest.fixture(scope="session")
def cityjson_seeds(data_dir) -> dict[str, tuple[dict, str | None]]:
    """name -> (document, CRS to pass): Zurich cropped to 4 buildings (+ parts, vertices re-indexed); the
    3D BAG and Den Haag files whole (they name no CRS: EPSG:7415 / EPSG:28992+5709 are given)."""
    z = json.loads((data_dir / "cityjson" / "zurich_subset_lod2.city.json").read_text())
    objs = z["CityObjects"]
    keep: list[str] = []
    for oid, o in objs.items():
        if o.get("type") == "Building" and o.get("children") and len(keep) < 12:
            keep += [oid] + [c for c in o["children"] if c in objs]
        if len(keep) >= 8:
            break
    used: set = set()
    for oid in keep:
        for g in objs[oid].get("geometry", []):
            _vertex_ids(g["boundaries"], used)
    m = {v: i for i, v in enumerate(sorted(used))}
    crop = {k: v for k, v in z.items() if k not in ("CityObjects", "vertices")}
    crop["vertices"] = [z["vertices"][v] for v in sorted(used)]
    crop["CityObjects"] = {}
    for oid in keep:
        o = copy.deepcopy(objs[oid])
        for g in o.get("geometry", []):
            g["boundaries"] = _reindex(g["boundaries"], m)
        crop["CityObjects"][oid] = o
    return Seeds({
        "zurich": (crop, None),
        "3dbag": (json.loads((data_dir / "cityjson" / "3dbag_denbosch_multi_lod.city.json").read_text()),
                  "EPSG:7415"),
        "denhaag": (json.loads((data_dir / "cityjson" / "denhaag_DH_01_subs.city.json").read_text()),
                    "EPSG:28992+5709"),
    })


@pytest.fixture(scope="session")
def tif_crop(data_dir, fuzz_dir) -> bytes:
    """A 40 x 40 window of the Slovenian DTM with the file's own profile (LZW float32, EPSG:3794)."""
    import rasterio
    from rasterio.windows import Window

    src = data_dir / "dtm" / "slovenia_TM1_564_146_dtm1m.tif"
    out = fuzz_dir / "seed_crop.tif"
    with rasterio.open(src) as ds:
        w = Window(300, 500, 40, 40)
        z = ds.read(1, window=w)
        prof = ds.profile.copy()
        prof.update(width=40, height=40, transform=ds.window_transform(w), tiled=False, blockxsize=None,
                    blockysize=None)
        prof = {k: v for k, v in prof.items() if v is not None}
        tags = ds.tags()
    with rasterio.open(out, "w", **prof) as dst:
        dst.write(z, 1)
        dst.update_tags(**tags)
    return Seed(out.read_bytes())


@pytest.fixture(scope="session")
def trixi_seed(data_dir) -> bytes:
    return Seed((data_dir / "dtm" / "nrw_dgm1_32_357_5646_decimated20m_trixi.txt").read_bytes())


@pytest.fixture(scope="session")
def xyz_seed(data_dir) -> bytes:
    """A DGM1-like `x y z` file: the first 12 x 12 nodes of the Trixi NRW grid."""
    vals = [ln.strip() for ln in (data_dir / "dtm" / "nrw_dgm1_32_357_5646_decimated20m_trixi.txt")
            .read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    nx, ny = int(vals[0]), int(vals[1])
    nums = np.array(vals[2:], dtype=float)
    xs, ys, z = nums[:nx], nums[nx:nx + ny], nums[nx + ny:].reshape(ny, nx)
    lines = ["x y z"] + [f"{xs[i]:.2f} {ys[j]:.2f} {z[j, i]:.2f}" for j in range(12) for i in range(12)]
    return Seed(("\n".join(lines) + "\n").encode())


@pytest.fixture(scope="session")
def laz_crop(data_dir, fuzz_dir) -> bytes:
    """The first 1500 points of the Autzen LAZ (LAS 1.2, point format 3, GeoTIFF keys in feet)."""
    import laspy

    las = laspy.read(str(data_dir / "pointcloud" / "autzen_trim.laz"))
    sub = laspy.LasData(las.header)
    sub.points = las.points[:1500].copy()
    out = fuzz_dir / "seed_crop.laz"
    sub.write(str(out))
    return Seed(out.read_bytes())


@pytest.fixture(scope="session")
def trajectory_seeds(fuzz_dir) -> dict[str, bytes]:
    from georef_fg.io.trajectory import write_trajectory_csv, write_tum

    rng = np.random.default_rng(8)
    k = 12
    times = 1000.0 + 0.01 * np.arange(k)
    t = np.column_stack([364560 + 0.2 * np.arange(k), 5621380 + rng.normal(0, 0.01, k), np.full(k, 55.0)])
    theta = np.column_stack([rng.normal(0, 0.01, k), rng.normal(0, 0.01, k), np.linspace(1.4, 1.5, k)])
    sig = np.tile([0.02, 0.02, 0.03, 1e-3, 1e-3, 2e-3], (k, 1))
    out = Seeds()
    for name, fn in (("csv", lambda p: write_trajectory_csv(p, times, t, theta, sig, {"n_points": np.arange(k)})),
                     ("tum", lambda p: write_tum(p, times, t, theta))):
        p = fuzz_dir / f"seed.{name}"
        fn(p)
        out[name] = Seed(p.read_bytes())
    return out


# ---------------------------------------------------------------------------------------------------------
# sanity of successful reads ("nothing silently wrong")
# ---------------------------------------------------------------------------------------------------------
class BadResult(AssertionError):
    """A reader returned, but its result is wrong ("nothing silently wrong"); `tag` names the kind."""

    def __init__(self, tag: str, detail: str) -> None:
        super().__init__(f"{tag}: {detail}")
        self.tag = tag


def _check_rejected(result) -> None:
    if result is not None:
        raise BadResult("truncated-file-read", "a truncated file was read without an error")


#: no coordinate of a local (ENU at the model) frame lies beyond the size of the Earth
MAX_LOCAL_M = 1.0e7


def _check_model(model) -> None:
    if model is None:
        return
    fmt = str(model.meta.get("format", "model")).lower()
    if model.frame is not None and not np.all(np.isfinite(model.frame.origin)):
        raise BadResult(f"{fmt}-frame", f"non-finite frame origin {model.frame.origin}")
    for f in model.facades:
        if not (np.all(np.isfinite(f.polygon)) and np.all(np.isfinite(f.plane.n)) and np.isfinite(f.plane.d)):
            raise BadResult(f"{fmt}-nonfinite", f"facade {f.id}: non-finite vertices or plane")
        if np.abs(f.polygon).max() > MAX_LOCAL_M:
            raise BadResult(f"{fmt}-far-coordinates", f"facade {f.id}: local coordinates up to "
                            f"{np.abs(f.polygon).max():.3g} m (frame origin {model.frame.origin})")


def _check_finite_json(info, what: str) -> None:
    if info is None:
        return
    try:
        json.dumps(info, allow_nan=False)
    except ValueError:
        raise BadResult(f"{what}-nonfinite-output", f"NaN/inf in the output {info}") from None


def _check_dtm(dtm) -> None:
    if dtm is None:
        return
    h = np.asarray(dtm.heights)
    assert not np.any(np.isinf(h)), "DTM with infinite heights"
    assert np.isfinite(h).any(), "DTM without a valid height"
    assert np.isfinite(dtm.resolution_m) and dtm.resolution_m > 0
    assert np.isfinite(dtm.x0) and np.isfinite(dtm.y0)


def _check_scan(scan) -> None:
    if scan is None:
        return
    P = np.asarray(scan.points)
    assert P.ndim == 2 and P.shape[1] == 3
    if scan.gps_time is not None:
        assert len(scan.gps_time) == len(P)


def _check_trajectory(tr) -> None:
    if tr is None:
        return  # an empty body (header only) is an empty trajectory, not an error
    assert np.all(np.isfinite(tr.times_s)) and np.all(np.diff(tr.times_s) > 0)
    assert np.all(np.isfinite(tr.t)) and np.all(np.isfinite(tr.theta))
    assert tr.t.shape == (len(tr), 3) and tr.theta.shape == (len(tr), 3)


def _check_finite_json_dtm(info) -> None:
    """describe_dtm: JSON-able; None stands for 'no valid height' (z_min/z_max), never NaN/inf."""
    _check_finite_json(info, "describe-dtm")


def _check_finite_json_scan(info) -> None:
    _check_finite_json(info, "describe-scan")


def checked(check: Callable[[Any], None], name: str, result: Any) -> None:
    """Apply a result check; a BadResult whose tag is a registered known bug is counted, not raised."""
    try:
        check(result)
    except BadResult as e:
        bug = next((b for b, spec in KNOWN_BUGS.items() if spec == ("BadResult", e.tag, "")), None)
        if bug is None or STRICT:
            raise
        STATS[name][f"KNOWN BUG {bug}"] += 1


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


# ---------------------------------------------------------------------------------------------------------
# building models (H1 readers)
# ---------------------------------------------------------------------------------------------------------
@fuzz_settings(40)
@given(data=st.data())
def test_fuzz_citygml_nrw_bytes(nrw_crop, fuzz_dir, data):
    from georef_fg.io.building_model import read_building_model

    p = _write(fuzz_dir / "nrw_bytes.gml", data.draw(mutate_bytes(nrw_crop, text=True)))
    checked(_check_model, "read_building_model", read_or_reject(read_building_model, p))


@fuzz_settings(40)
@given(data=st.data())
def test_fuzz_citygml_nrw_elements(nrw_crop, fuzz_dir, data):
    from georef_fg.io.citygml import read_citygml

    p = _write(fuzz_dir / "nrw_elements.gml", data.draw(mutate_xml(nrw_crop)))
    checked(_check_model, "read_citygml", read_or_reject(read_citygml, p))


@fuzz_settings(8)
@given(data=st.data())
def test_fuzz_citygml_lod3(lod3_seed, fuzz_dir, data):
    from georef_fg.io.building_model import read_building_model

    mutated = data.draw(st.one_of(mutate_bytes(lod3_seed, text=True), mutate_xml(lod3_seed)))
    p = _write(fuzz_dir / "lod3.xml", mutated)
    checked(_check_model, "read_building_model", read_or_reject(read_building_model, p))


@fuzz_settings(45)
@given(data=st.data())
def test_fuzz_cityjson(cityjson_seeds, fuzz_dir, data):
    from georef_fg.io.building_model import read_building_model
    from georef_fg.io.cityjson import read_cityjson

    name = data.draw(st.sampled_from(sorted(cityjson_seeds)))
    doc, crs = cityjson_seeds[name]
    if data.draw(st.booleans()):
        mutated = data.draw(mutate_json(doc, _json_regions(doc)))
    else:
        mutated = data.draw(mutate_bytes(json.dumps(doc).encode(), text=True))
    p = _write(fuzz_dir / f"{name}.city.json", mutated)
    reader = data.draw(st.sampled_from([read_building_model, read_cityjson]))
    checked(_check_model, reader.__name__, read_or_reject(reader, p, crs=crs))


@fuzz_settings(12)
@given(data=st.data())
def test_fuzz_describe_building_model(nrw_crop, cityjson_seeds, fuzz_dir, data):
    from georef_fg.io.model_stats import describe_building_model

    if data.draw(st.booleans()):
        p = _write(fuzz_dir / "describe.gml", data.draw(st.one_of(mutate_bytes(nrw_crop, text=True),
                                                                  mutate_xml(nrw_crop))))
        crs, fmt = None, "citygml"
    else:
        doc, crs = cityjson_seeds["denhaag"]
        p = _write(fuzz_dir / "describe.city.json", data.draw(mutate_json(doc, _json_regions(doc))))
        fmt = "cityjson"
    info = read_or_reject(describe_building_model, p, crs=crs)
    checked(lambda i: _check_finite_json(i, f"describe-{fmt}"), "describe_building_model", info)


# ---------------------------------------------------------------------------------------------------------
# DTMs (H2 readers)
# ---------------------------------------------------------------------------------------------------------
@fuzz_settings(40)
@given(data=st.data())
def test_fuzz_geotiff(tif_crop, fuzz_dir, native, data):
    p = _write(fuzz_dir / "crop.tif", data.draw(mutate_bytes(tif_crop, text=False)))
    native.call("georef_fg.io.dtm:read_dtm", p, check="_check_dtm")
    native.call("georef_fg.io.dtm:describe_dtm", p, check="_check_finite_json_dtm")


@pytest.mark.parametrize("keep", [0, 8, 300, 4096, 200_000, 2_000_000])
def test_truncated_full_geotiff(data_dir, fuzz_dir, native, keep):
    p = _write(fuzz_dir / f"trunc_{keep}.tif",
               (data_dir / "dtm" / "slovenia_TM1_564_146_dtm1m.tif").read_bytes()[:keep])
    native.call("georef_fg.io.dtm:read_dtm", p, check="_check_rejected")
    native.call("georef_fg.io.dtm:describe_dtm", p, check="_check_rejected")


@fuzz_settings(50)
@given(data=st.data())
def test_fuzz_trixi_text(trixi_seed, fuzz_dir, data):
    from georef_fg.io.dtm import describe_dtm, read_dtm

    p = _write(fuzz_dir / "trixi.txt", data.draw(mutate_bytes(trixi_seed, text=True)))
    _check_dtm(read_or_reject(read_dtm, p, crs="EPSG:25832"))
    _check_finite_json_dtm(read_or_reject(describe_dtm, p))


@fuzz_settings(50)
@given(data=st.data())
def test_fuzz_xyz_text(xyz_seed, fuzz_dir, data):
    from georef_fg.io.dtm import describe_dtm, read_dtm

    gz = data.draw(st.booleans())
    raw = data.draw(mutate_bytes(xyz_seed, text=True))
    if gz:
        import gzip

        raw = gzip.compress(raw, mtime=0)
        if data.draw(st.booleans()):  # corrupt the compressed stream too
            raw = data.draw(mutate_bytes(raw, text=False, max_ops=1))
    p = _write(fuzz_dir / ("grid.xyz.gz" if gz else "grid.xyz"), raw)
    _check_dtm(read_or_reject(read_dtm, p, crs="EPSG:25832"))
    _check_finite_json_dtm(read_or_reject(describe_dtm, p))


# ---------------------------------------------------------------------------------------------------------
# scans (H2 readers)
# ---------------------------------------------------------------------------------------------------------
@fuzz_settings(50)
@given(data=st.data())
def test_fuzz_laz(laz_crop, fuzz_dir, native, data):
    lo = 0
    if data.draw(st.booleans()):  # only the compressed point stream (+ chunk table): lazrs' decoder
        lo = int.from_bytes(laz_crop[96:100], "little") + 8
    p = _write(fuzz_dir / "crop.laz", data.draw(mutate_bytes(laz_crop, text=False, lo=lo)))
    native.call("georef_fg.io.scans:read_scan", p, require_gps_time=data.draw(st.booleans()), check="_check_scan")
    native.call("test_fuzz_readers:count_chunks", p)
    native.call("georef_fg.io.scans:describe_scan", p, check="_check_finite_json_scan")


@pytest.mark.parametrize("keep", [0, 100, 227, 1000, 300_000])
def test_truncated_full_laz(data_dir, fuzz_dir, native, keep):
    p = _write(fuzz_dir / f"trunc_{keep}.laz", (data_dir / "pointcloud" / "autzen_trim.laz").read_bytes()[:keep])
    native.call("georef_fg.io.scans:read_scan", p, check="_check_rejected")
    native.call("georef_fg.io.scans:describe_scan", p, check="_check_rejected")


# ---------------------------------------------------------------------------------------------------------
# trajectories (H2 readers)
# ---------------------------------------------------------------------------------------------------------
@fuzz_settings(80)
@given(data=st.data())
def test_fuzz_trajectory_csv(trajectory_seeds, fuzz_dir, data):
    from georef_fg.io.trajectory import read_trajectory_csv

    p = _write(fuzz_dir / "traj.csv", data.draw(mutate_bytes(trajectory_seeds["csv"], text=True)))
    _check_trajectory(read_or_reject(read_trajectory_csv, p))


@fuzz_settings(80)
@given(data=st.data())
def test_fuzz_tum(trajectory_seeds, fuzz_dir, data):
    from georef_fg.io.trajectory import read_tum

    p = _write(fuzz_dir / "traj.tum", data.draw(mutate_bytes(trajectory_seeds["tum"], text=True)))
    _check_trajectory(read_or_reject(read_tum, p))


# ---------------------------------------------------------------------------------------------------------
# CRS names and frame dicts (H2 crs.py): what the readers pass on from srsName / referenceSystem / toml
# ---------------------------------------------------------------------------------------------------------
CRS_SEEDS = ["urn:adv:crs:ETRS89_UTM32*DE_DHHN2016_NH*GCG2016", "urn:adv:crs:ETRS89_UTM32*DE_DHHN92_NH",
             "urn:ogc:def:crs,crs:EPSG::25832,crs:EPSG::7837", "urn:ogc:def:crs:EPSG::32632", "EPSG:25832+7837",
             "EPSG:3794", "https://www.opengis.net/def/crs/EPSG/0/2056", "EPSG:28992+5709", "LOCAL", "25832"]


@fuzz_settings(30)  # pyproj's name lookup takes ~0.1 s per unknown name
@given(data=st.data())
def test_fuzz_crs_names(data):
    from georef_fg.crs import resolve_crs

    seed = data.draw(st.sampled_from(CRS_SEEDS)).encode()
    name = data.draw(st.one_of(mutate_bytes(seed, text=True), st.binary(max_size=40))).decode("utf-8", "replace")
    read_or_reject(resolve_crs, name, source="srsName")


@fuzz_settings(60)
@given(data=st.data())
def test_fuzz_frame_dict(data):
    from georef_fg.crs import LocalFrame

    d: dict[str, Any] = {"crs": "EPSG:25832+7837", "origin": [364560.0, 5621380.0, 55.0]}
    for key in data.draw(st.lists(st.sampled_from(["crs", "origin", "origin_item", "drop"]), min_size=1,
                                  max_size=2)):
        if key == "drop":
            d.pop(data.draw(st.sampled_from(["crs", "origin"])), None)
        elif key == "origin_item" and isinstance(d.get("origin"), list) and d["origin"]:
            d["origin"][data.draw(st.integers(0, len(d["origin"]) - 1))] = data.draw(st.sampled_from(BAD_VALUES))
        else:
            d[key.split("_")[0]] = copy.deepcopy(data.draw(st.sampled_from(BAD_VALUES + CRS_SEEDS)))
    frame = read_or_reject(LocalFrame.from_dict, d, source="dataset.toml")
    if frame is not None:
        assert np.all(np.isfinite(frame.origin))
