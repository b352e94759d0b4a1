"""Epoch checkpoints of a running estimator: crash safety for long runs, continued by `georef-fg run --resume`.

Who checkpoints how (docs/decisions.md #14):
- LKF and IEKF: every `estimation.checkpoint_every_epochs` epochs their whole state (x, P, constraint-plane
  layout, plane initialisation epochs, the previous epoch time) and their per-epoch outputs so far are written;
  `--resume` restores them exactly (float64, no re-computation) and continues with the next epoch, so a
  resumed run is bit-identical to an uninterrupted one.
- Graph estimators (isam2, fixed-lag, smoother): no epoch checkpoints. Their state lives in gtsam objects that
  cannot be written and read back exactly from Python (see decisions.md); a run killed inside one restarts that
  estimator at epoch 0 - deterministic, hence identical. Finished estimators are never re-run (the per-estimator
  completion records of georef_fg.pipeline).

Files in `<out>/.checkpoints/` (every file written atomically: a temporary file, then os.replace):
- `<name>.epochs-<a>-<b>.npz`, one chunk per checkpoint: the per-epoch outputs of epochs [a, b) (`o:<key>`
  arrays, `l:<key>` lists as UTF-8 JSON), the caller's extra per-epoch arrays (`x:<key>`, the pipeline's
  assignment inputs) and the estimator's state after epoch b (`s:<key>` arrays, `j:<key>` UTF-8 JSON of other
  values); numpy only, no pickles. Chunks hold only the new
  epochs, so writing checkpoints costs O(K) over a run, not O(K^2 / N).
- `<name>.checkpoint.json`, the manifest, written after its chunk: format, estimator, fingerprint (the run
  configuration, the dataset, the epoch stream and the estimator code, see georef_fg.pipeline), epochs done /
  total, the estimator's runtime so far and the chunks with their sha256. A kill at any moment leaves a manifest
  naming only complete chunks; a chunk written after the last manifest is ignored and removed on resume.

Resuming checks the manifest's fingerprint (a checkpoint of another configuration, dataset, epoch count or code
version is refused with a warning naming the difference: the estimator starts at epoch 0) and every chunk's
sha256 (a damaged checkpoint is refused the same way); it never raises for a bad checkpoint.

Estimator side (the hook; georef_fg.estimators.lkf / iekf):
    ck = checkpoint_of(ctx)                     # a no-op object without checkpoints
    k0 = ck.restore(outputs)                    # fills outputs[key][:k0] in place, returns k0 (0: fresh)
    if k0: state = ck.state                     # what save() was given
    for k in range(k0, K): ...; if ck.due(k + 1): ck.save(k + 1, outputs, state)
`outputs`: name -> (K, ...) numpy array or a list (of frozensets / JSON values) holding epoch k at index k.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import logging
import re
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

log = logging.getLogger(__name__)

MANIFEST_FORMAT = "georef_fg-epoch-checkpoint"
FORMAT_VERSION = 1
MANIFEST_SUFFIX = ".checkpoint.json"
_CHUNK_RE = r"\.epochs-(\d+)-(\d+)\.npz"


class CheckpointRefused(Exception):
    """A checkpoint that must not be used (other run, damaged file); the message says why."""


# -------------------------------------------------------------------------------------------- encoding
def _encode_list(items: list[Any]) -> Any:
    """A list output: a list of sets of strings (the IEKF's plane ids per epoch) takes the fast path."""
    if items and all(isinstance(x, (frozenset, set)) for x in items) and \
            all(isinstance(y, str) for x in items for y in x):
        return {"frozensets": [sorted(x) for x in items]}
    return _encode_item(items)


def _encode_item(v: Any) -> Any:
    if isinstance(v, (frozenset, set)):
        return {"frozenset": sorted(_encode_item(x) for x in v)}
    if isinstance(v, (list, tuple)):
        return [_encode_item(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _encode_item(x) for k, x in v.items()}
    if isinstance(v, np.generic):
        return v.item()
    return v


def _decode_item(v: Any) -> Any:
    if isinstance(v, dict):
        if set(v) == {"frozensets"}:
            return [frozenset(x) for x in v["frozensets"]]
        if set(v) == {"frozenset"}:
            return frozenset(_decode_item(x) for x in v["frozenset"])
        return {k: _decode_item(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_decode_item(x) for x in v]
    return v


def _json_array(value: Any, encoded: bool = False) -> np.ndarray:
    """JSON text as a uint8 array (a numpy str array would store 4 bytes per character)."""
    v = value if encoded else _encode_item(value)
    return np.frombuffer(json.dumps(v, allow_nan=True).encode("utf-8"), dtype=np.uint8)


def _json_value(a: np.ndarray) -> Any:
    return _decode_item(json.loads(np.asarray(a, dtype=np.uint8).tobytes().decode("utf-8")))


def _is_array_like(v: Any) -> bool:
    return isinstance(v, (np.ndarray, np.generic, bool, int, float)) and not isinstance(v, str)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _atomic_write(path: Path, data: bytes) -> None:
    from georef_fg.io.results import atomic_write_bytes

    atomic_write_bytes(path, data)


# ------------------------------------------------------------------------------------------ the object
class NullCheckpoint:
    """No checkpoints (estimators run outside the pipeline, or checkpoint_every_epochs = 0 and no resume)."""

    every = 0
    start = 0
    state: dict[str, Any] | None = None
    runtime_before_s = 0.0

    def restore(self, outputs: Mapping[str, Any]) -> int:
        return 0

    def due(self, done: int) -> bool:
        return False

    def save(self, done: int, outputs: Mapping[str, Any], state: Mapping[str, Any]) -> None:
        pass


NO_CHECKPOINT = NullCheckpoint()


def checkpoint_of(ctx: Any) -> "EpochCheckpoint | NullCheckpoint":
    """The checkpoint object of an EstimationContext (NO_CHECKPOINT when it has none)."""
    ck = getattr(ctx, "checkpoint", None)
    return NO_CHECKPOINT if ck is None else ck


class EpochCheckpoint:
    """Epoch checkpoints of one estimator in one run (see the module docstring).

    directory: `<out>/.checkpoints`; name: the estimator's registry name; fingerprint: identifies the run
    (configuration, dataset, epochs, code; a checkpoint with another one is refused); every: checkpoint period
    in epochs (0: none are written, an existing one is still resumed); n_epochs: epochs of the run; extra:
    name -> (n_epochs, ...) arrays the caller fills per epoch and wants back on resume (saved with every chunk,
    restored by `restore_extra`).
    """

    def __init__(self, directory: str | Path, name: str, fingerprint: str, every: int, n_epochs: int,
                 extra: Mapping[str, np.ndarray] | None = None) -> None:
        if every < 0:
            raise ValueError("checkpoint period must be >= 0")
        if not re.fullmatch(r"[A-Za-z0-9_.+-]+", name):
            raise ValueError(f"estimator name {name!r} is not usable as a file name")
        self.directory = Path(directory)
        self.name = name
        self.fingerprint = fingerprint
        self.fingerprint_parts: dict[str, Any] = {}    # what the fingerprint hashes (named in a refusal)
        self.every = int(every)
        self.n_epochs = int(n_epochs)
        self.extra: dict[str, np.ndarray] = dict(extra or {})
        self.start = 0                       # epochs restored
        self.state: dict[str, Any] | None = None
        self.runtime_before_s = 0.0          # estimator run time of the sessions before this one
        self.saved_upto = 0                  # epochs covered by chunks named in the manifest
        self.n_saved = 0                     # checkpoints written by this session
        self.save_s = 0.0                    # time spent writing them
        self._chunks: list[dict[str, Any]] = []
        self._loaded: dict[str, Any] = {}
        self._t0 = time.perf_counter()

    # ---------------------------------------------------------------------------------------- paths
    @property
    def manifest_path(self) -> Path:
        return self.directory / f"{self.name}{MANIFEST_SUFFIX}"

    def chunk_path(self, a: int, b: int) -> Path:
        return self.directory / f"{self.name}.epochs-{a:08d}-{b:08d}.npz"

    def files(self) -> list[Path]:
        """The chunk files of this estimator in the folder (named in the manifest or not)."""
        pat = re.compile(re.escape(self.name) + _CHUNK_RE + "$")
        return sorted(p for p in self.directory.glob(f"{self.name}.epochs-*.npz") if pat.match(p.name))

    # ----------------------------------------------------------------------------------------- resume
    def load(self) -> bool:
        """Read the newest valid checkpoint, if any; True when one was restored (self.start > 0).

        A missing checkpoint is silent; one of another run or a damaged one is refused with a warning (the
        estimator then starts at epoch 0) and removed. Chunks not named by the manifest are removed."""
        if not self.manifest_path.is_file():
            self._remove_unlisted()
            return False
        try:
            self._load()
        except CheckpointRefused as e:
            log.warning("%s: checkpoint %s refused: %s; %s starts at epoch 0", self.name, self.manifest_path, e,
                        self.name)
            self.clear()
            self.start, self.state, self.runtime_before_s, self.saved_upto = 0, None, 0.0, 0
            self._chunks, self._loaded = [], {}
            return False
        self._remove_unlisted()
        log.info("%s: resuming from its checkpoint after epoch %d of %d", self.name, self.start, self.n_epochs)
        return self.start > 0

    def _load(self) -> None:
        try:
            man = json.loads(self.manifest_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise CheckpointRefused(f"unreadable manifest ({e})") from None
        if not isinstance(man, dict) or man.get("format") != MANIFEST_FORMAT:
            raise CheckpointRefused("not an epoch-checkpoint manifest")
        if man.get("format_version") != FORMAT_VERSION:
            raise CheckpointRefused(f"format version {man.get('format_version')} (this version reads "
                                    f"{FORMAT_VERSION})")
        if man.get("estimator") != self.name:
            raise CheckpointRefused(f"written for estimator {man.get('estimator')!r}")
        if man.get("fingerprint") != self.fingerprint:
            diff = man.get("fingerprint_parts") or {}
            mine = self.fingerprint_parts
            names = sorted(k for k in set(diff) | set(mine) if diff.get(k) != mine.get(k))
            what = ", ".join(names) if names else "configuration, dataset, epochs or code"
            raise CheckpointRefused(f"written by another run (differs in: {what})")
        if man.get("epochs_total") != self.n_epochs:
            raise CheckpointRefused(f"written for {man.get('epochs_total')} epochs, this run has {self.n_epochs}")
        done = man.get("epochs_done")
        chunks = man.get("chunks")
        if not isinstance(done, int) or not isinstance(chunks, list) or not 0 < done <= self.n_epochs:
            raise CheckpointRefused("manifest without a valid epoch count / chunk list")
        pos = 0
        parts: list[dict[str, np.ndarray]] = []
        for c in chunks:
            try:
                fname, a, b, sha = c["file"], int(c["start"]), int(c["end"]), c["sha256"]
            except (KeyError, TypeError, ValueError):
                raise CheckpointRefused("malformed chunk entry") from None
            p = self.directory / str(fname)
            if a != pos or b <= a or p.parent != self.directory or p.name != self.chunk_path(a, b).name:
                raise CheckpointRefused(f"chunk {fname!r} out of sequence")
            if not p.is_file():
                raise CheckpointRefused(f"chunk {fname} missing")
            if _sha256(p) != sha:
                raise CheckpointRefused(f"chunk {fname} damaged (sha256 differs)")
            try:
                with np.load(p, allow_pickle=False) as z:
                    parts.append({k: z[k] for k in z.files})
            except (OSError, ValueError, EOFError) as e:
                raise CheckpointRefused(f"chunk {fname} unreadable ({e})") from None
            pos = b
        if pos != done:
            raise CheckpointRefused(f"chunks cover {pos} epochs, the manifest says {done}")
        loaded: dict[str, Any] = {}
        keys = [k for k in parts[0] if k[:2] in ("o:", "l:", "x:")]
        for k in keys:
            if any(k not in part for part in parts):
                raise CheckpointRefused(f"output {k[2:]!r} missing in a chunk")
            if k.startswith("l:"):                                   # a list output
                items: list[Any] = []
                for part in parts:
                    try:
                        items.extend(_json_value(part[k]))
                    except (UnicodeDecodeError, json.JSONDecodeError, TypeError) as e:
                        raise CheckpointRefused(f"output {k[2:]!r} unreadable ({e})") from None
                k = "o:" + k[2:]
                loaded[k] = items
            else:
                try:
                    loaded[k] = np.concatenate([part[k] for part in parts], axis=0)
                except ValueError as e:
                    raise CheckpointRefused(f"output {k[2:]!r} inconsistent between chunks ({e})") from None
            if len(loaded[k]) != done:
                raise CheckpointRefused(f"output {k[2:]!r} has {len(loaded[k])} epochs, expected {done}")
        last = parts[-1]
        state: dict[str, Any] = {}
        for k in last:
            if k.startswith("s:"):
                a = last[k]
                state[k[2:]] = a.item() if a.ndim == 0 else a
            elif k.startswith("j:"):
                try:
                    state[k[2:]] = _json_value(last[k])
                except (UnicodeDecodeError, json.JSONDecodeError, TypeError) as e:
                    raise CheckpointRefused(f"state {k[2:]!r} unreadable ({e})") from None
        self._loaded = loaded
        self._chunks = list(chunks)
        self.state = state
        self.start = self.saved_upto = done
        rt = man.get("runtime_s")
        self.runtime_before_s = float(rt) if isinstance(rt, (int, float)) else 0.0

    def restore(self, outputs: Mapping[str, Any]) -> int:
        """Copy the restored per-epoch outputs into `outputs` (arrays: rows [0, start); lists: replaced) and
        return self.start (0 when nothing was restored). A mismatch with the estimator's outputs (other keys,
        shapes) is an error: the fingerprint covers the code, so it means a bug, not a stale file."""
        if not self.start:
            return 0
        for key, dst in outputs.items():
            src = self._loaded.get("o:" + key)
            if src is None:
                raise ValueError(f"{self.name}: checkpoint has no output {key!r}")
            if isinstance(dst, list):
                dst[:] = list(src)
            else:
                if tuple(src.shape[1:]) != tuple(dst.shape[1:]):
                    raise ValueError(f"{self.name}: checkpoint output {key!r} has shape {src.shape}, the "
                                     f"estimator's {dst.shape}")
                dst[:self.start] = src
        return self.start

    def restore_extra(self) -> None:
        """Copy the restored extra arrays into self.extra (rows [0, start))."""
        for key, dst in self.extra.items():
            src = self._loaded.get("x:" + key)
            if self.start and src is not None:
                dst[:self.start] = src

    # ------------------------------------------------------------------------------------------- save
    def due(self, done: int) -> bool:
        """Write a checkpoint after `done` epochs? (every N epochs, not after the last one)."""
        return self.every > 0 and done % self.every == 0 and self.saved_upto < done < self.n_epochs

    def save(self, done: int, outputs: Mapping[str, Any], state: Mapping[str, Any] | Callable[[], Mapping]
             ) -> None:
        """Write the chunk of epochs [saved_upto, done) with the state after epoch `done`, then the manifest."""
        t0 = time.perf_counter()
        if callable(state):
            state = state()
        a, b = self.saved_upto, int(done)
        if not a < b <= self.n_epochs:
            raise ValueError(f"checkpoint after epoch {b}: epochs [{a}, {b}) are not a new range")
        arrays: dict[str, np.ndarray] = {}
        for key, v in outputs.items():
            if isinstance(v, list):
                arrays["l:" + key] = _json_array(_encode_list(list(v[a:b])), encoded=True)
            else:
                arrays["o:" + key] = np.ascontiguousarray(v[a:b])
        for key, v in self.extra.items():
            arrays["x:" + key] = np.ascontiguousarray(v[a:b])
        for key, v in state.items():
            if _is_array_like(v):
                arrays["s:" + key] = np.asarray(v)
            else:
                arrays["j:" + key] = _json_array(v)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        data = buf.getvalue()
        path = self.chunk_path(a, b)
        _atomic_write(path, data)
        chunks = self._chunks + [{"file": path.name, "start": a, "end": b,
                                  "sha256": hashlib.sha256(data).hexdigest()}]
        # the estimator's run time so far, without the checkpoint writing (this one and the earlier ones)
        runtime = self.runtime_before_s + (t0 - self._t0) - self.save_s
        manifest = {
            "format": MANIFEST_FORMAT, "format_version": FORMAT_VERSION, "estimator": self.name,
            "fingerprint": self.fingerprint, "fingerprint_parts": self.fingerprint_parts,
            "epochs_done": b, "epochs_total": self.n_epochs, "every": self.every, "runtime_s": runtime,
            "chunks": chunks,
            "written": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        }
        _atomic_write(self.manifest_path, (json.dumps(manifest, indent=1) + "\n").encode())
        self._chunks = chunks
        self.saved_upto = b
        self.n_saved += 1
        self.save_s += time.perf_counter() - t0

    # ---------------------------------------------------------------------------------------- cleanup
    def clear(self) -> None:
        """Remove this estimator's checkpoint (manifest first: never a manifest naming missing chunks)."""
        self.manifest_path.unlink(missing_ok=True)
        for p in self.files():
            p.unlink(missing_ok=True)

    def _remove_unlisted(self) -> None:
        listed = {c.get("file") for c in self._chunks if isinstance(c, dict)}
        for p in self.files():
            if p.name not in listed:
                p.unlink(missing_ok=True)


def remove_stale_temporaries(folder: str | Path) -> int:
    """Remove temporary files of interrupted atomic writes (`.<name>.<random>.tmp`, georef_fg.io.results) in
    `folder`; returns how many."""
    n = 0
    d = Path(folder)
    if not d.is_dir():
        return 0
    for p in d.glob(".*.tmp"):
        if p.is_file():
            p.unlink(missing_ok=True)
            n += 1
    return n


# ------------------------------------------------------------------------------------------- fingerprints
#: package parts whose code cannot change an estimator's output for a given epoch stream
_CODE_EXCLUDED = ("report", "studies", "sim")
_CODE_DIGEST: str | None = None


def code_digest() -> str:
    """sha256 of the package's Python sources that shape an estimator's numbers (all but report/, studies/,
    sim/; the data they produce is fingerprinted by epoch_digest), computed once per process."""
    global _CODE_DIGEST
    if _CODE_DIGEST is None:
        root = Path(__file__).resolve().parent
        h = hashlib.sha256()
        for p in sorted(root.rglob("*.py")):
            rel = p.relative_to(root)
            if rel.parts[0] in _CODE_EXCLUDED:
                continue
            h.update(str(rel).encode() + b"\0" + p.read_bytes() + b"\0")
        _CODE_DIGEST = h.hexdigest()[:16]
    return _CODE_DIGEST


def epoch_digest(epochs: Any, dt_s: float, initial: Any) -> str:
    """sha256 of the epoch stream an estimator consumes: times, body-frame points, scanner ids, pose
    information (values and sigmas), plus dt and the initial state. ~0.05 s for the 2482-epoch canyon."""
    h = hashlib.sha256()
    h.update(np.float64(dt_s).tobytes())
    for arr in (initial.pose.t, initial.pose.theta, initial.velocity_mps, initial.angular_velocity_radps):
        h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    for e in epochs:
        h.update(np.array([e.index], dtype=np.int64).tobytes() + np.float64(e.time_s).tobytes())
        pts = np.ascontiguousarray(e.points_b, dtype=np.float64)
        h.update(np.int64(pts.shape[0]).tobytes() + pts.tobytes())
        h.update(np.ascontiguousarray(e.scanner_id, dtype=np.int64).tobytes())
        po = e.pose_obs
        if po is None:
            h.update(b"-")
        else:
            h.update(np.concatenate([np.asarray(po.t, float), np.asarray(po.theta, float),
                                     [po.sigma_position_m, po.sigma_orientation_rad]]).astype(np.float64)
                     .tobytes())
    return h.hexdigest()[:16]


def files_digest(root: str | Path | None, exclude: str | Path | None = None) -> str | None:
    """Digest of the dataset folder's files by (relative path, size, modification time): a model or DTM
    replaced under the same path invalidates checkpoints (the scans are covered by epoch_digest). Files under
    `exclude` (a results folder inside the dataset folder) are left out."""
    if root is None or not Path(root).is_dir():
        return None
    r = Path(root)
    skip = None if exclude is None else Path(exclude).resolve()
    h = hashlib.sha256()
    for p in sorted(r.rglob("*")):
        if skip is not None and (p.resolve() == skip or skip in p.resolve().parents):
            continue
        if p.is_file():
            st = p.stat()
            h.update(f"{p.relative_to(r)}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


def make_fingerprint(parts: Mapping[str, Any]) -> str:
    """One hex digest of named fingerprint parts (stored with the parts, so a refusal can name the one that
    differs)."""
    return hashlib.sha256(json.dumps(dict(parts), sort_keys=True).encode()).hexdigest()[:16]


def open_checkpoint(directory: str | Path, name: str, parts: Mapping[str, Any], every: int, n_epochs: int,
                    resume: bool, extra: Mapping[str, np.ndarray] | None = None) -> EpochCheckpoint:
    """An EpochCheckpoint for estimator `name`; with resume=True the newest valid checkpoint is loaded
    (warning and a fresh start when it is refused), without it any old one is removed."""
    ck = EpochCheckpoint(directory, name, make_fingerprint(parts), every, n_epochs, extra)
    ck.fingerprint_parts = dict(parts)
    if resume:
        ck.load()
        ck.restore_extra()
    else:
        ck.clear()
    return ck


__all__ = ["EpochCheckpoint", "NullCheckpoint", "NO_CHECKPOINT", "CheckpointRefused", "checkpoint_of",
           "open_checkpoint", "make_fingerprint", "code_digest", "epoch_digest", "files_digest",
           "remove_stale_temporaries", "MANIFEST_SUFFIX"]

