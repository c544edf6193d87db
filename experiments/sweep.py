"""Resumable sweeps: a fixed list of items computed in fixed-size chunks, each chunk saved atomically.

Owns `open_sweep` (the folder `<out>/<name>/`, its `manifest.json`, a lock), `Sweep.run` (load what is
finished, compute the rest with a caller's chunk function, concatenate), `SweepMismatch`, and the readers
`read_manifest`, `finished_item` and `item_chunk` (where to rerun one item) that `paco view` uses on a
finished or running sweep.

The engine knows nothing about what an item is: the caller gives a manifest (a JSON-able dict of every
setting that decides the results), the number of items and the chunk size, and a function from a chunk's
item indices to per-item arrays. Chunk c holds items [c * chunk, (c + 1) * chunk); the last chunk is
padded by repeating its last item, so one compiled shape serves every chunk, and the padded rows are
dropped before saving. A chunk file `chunk-00012.npz` is written to a temporary file in the same folder,
flushed, fsynced and renamed, so it either exists whole or not at all; it carries the manifest's digest and
its item indices, and a file that does not read back whole, or belongs to another manifest, is recomputed.
Started again with the same manifest, a sweep loads its finished chunks and computes only the missing
ones, so its result is the same arrays whether or not it was interrupted. Started with a different
manifest, it fails before any work, naming the fields that differ.

The manifest also records a digest of every source file that determines the results (`code_digest`: the
packages `paco_jax`, `envs`, `proposals` and the experiment's own modules). Resuming after one of them
changed refuses (`SweepCodeChanged`, naming the files), because the finished chunks were computed by other
code; `allow_code_change=True` resumes anyway and `Sweep.code_changes` lists the files, which the table's
provenance then states.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tqdm import tqdm

MANIFEST_NAME = "manifest.json"
CHUNK_FILE = re.compile(r"^chunk-(\d{5,})\.npz$")
TEMP_PREFIX = ".partial-"  # temporary files of an unfinished write; a killed run can leave them behind
LOCK_NAME = ".lock"
_RESERVED = ("sweep_items", "sweep_chunk_size", "sweep_code")  # the engine's own manifest fields
_CODE_KEY = "sweep_code"
REPO_ROOT = Path(__file__).resolve().parents[1]
RESULT_PACKAGES = ("paco_jax", "envs", "proposals")  # the code under every simulated result
_DIGEST_KEY, _INDICES_KEY, _NOTE_KEY = "__manifest_digest__", "__indices__", "__note__"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class SweepMismatch(ValueError):
    """The folder holds a sweep started with other settings."""


class SweepBusy(RuntimeError):
    """Another process is running this sweep."""


class SweepCodeChanged(SweepMismatch):
    """The sweep's finished chunks were computed by code that has changed since."""


def code_digest(modules=(), packages=RESULT_PACKAGES, root: Path = REPO_ROOT) -> dict:
    """{relative path: sha256} of every .py file of `packages` and of the extra `modules` (dotted names)."""
    paths = [path for package in packages for path in sorted((root / package).rglob("*.py"))]
    paths += [root / (module.replace(".", "/") + ".py") for module in modules]
    digests = {}
    for path in paths:
        try:
            digests[str(path.relative_to(root))] = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
        except OSError as error:
            raise ValueError(f"code_digest: cannot read {path}: {error}") from None
    return dict(sorted(digests.items()))


def code_differences(wanted: dict, stored: dict) -> list[str]:
    """The files that changed, appeared or disappeared between two code digests."""
    changed = [f"{path} (changed)" for path in sorted(set(wanted) & set(stored)) if wanted[path] != stored[path]]
    added = [f"{path} (new)" for path in sorted(set(wanted) - set(stored))]
    removed = [f"{path} (removed)" for path in sorted(set(stored) - set(wanted))]
    return changed + added + removed


class SweepResult(NamedTuple):
    outcomes: dict  # field -> array over all items, in item order
    loaded_chunks: int  # finished chunks read back from disk
    computed_chunks: int  # chunks computed by this run
    compute_s: float  # wall time spent in the chunk function (this run)
    notes: tuple  # per chunk, the note it was computed with (e.g. the code revision)


def chunk_name(chunk: int) -> str:
    return f"chunk-{chunk:05d}.npz"


def chunk_items(items: int, chunk_size: int, chunk: int) -> np.ndarray:
    """The item indices of chunk `chunk` of a sweep over `items` items."""
    count = -(-items // chunk_size)
    if not 0 <= chunk < count:
        raise ValueError(f"chunk must be in [0, {count}), got {chunk}")
    return np.arange(chunk * chunk_size, min(items, (chunk + 1) * chunk_size), dtype=np.int64)


def padded_chunk_items(items: int, chunk_size: int, chunk: int) -> np.ndarray:
    """`chunk_items` padded to `chunk_size` by repeating the last item: what the chunk function receives."""
    real = chunk_items(items, chunk_size, chunk)
    return np.concatenate([real, np.full(chunk_size - len(real), real[-1], np.int64)])


class ItemChunk(NamedTuple):
    """Where one item is computed: its chunk, that chunk's padded item indices, and the item's row in it."""

    chunk: int
    items: np.ndarray  # what the chunk function receives for this chunk
    row: int  # the item's position in `items`


def item_chunk(items: int, chunk_size: int, item: int) -> ItemChunk:
    """The chunk that computes `item`: to rerun one item exactly as the sweep did, rerun this whole chunk (the
    same compiled batch, the same padded rows in the same order) and take row `row`."""
    if not 0 <= item < items:
        raise ValueError(f"item must be in [0, {items}), got {item}")
    chunk, row = divmod(item, chunk_size)
    return ItemChunk(chunk, padded_chunk_items(items, chunk_size, chunk), row)


def canonical(manifest: dict) -> dict:
    """The manifest as JSON gives it back (tuples become lists), so a stored one compares equal."""
    return json.loads(json.dumps(manifest, sort_keys=True))


def digest(manifest: dict) -> str:
    """The digest a chunk file carries: the settings, not the code digest (which `open_sweep` checks itself)."""
    settings = {key: value for key, value in canonical(manifest).items() if key != _CODE_KEY}
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()


def read_manifest(folder) -> dict:
    """The manifest of the sweep in `folder`; FileNotFoundError (naming the folder) where there is none."""
    path = Path(folder) / MANIFEST_NAME
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"no sweep in {str(folder)!r}: {MANIFEST_NAME} is missing") from None
    except (OSError, ValueError) as error:
        raise ValueError(f"the sweep manifest {str(path)!r} cannot be read: {error}") from None


def manifest_differences(wanted: dict, stored: dict) -> list[str]:
    """'field (this run X, stored Y)' for every field whose value differs or exists on one side only."""
    wanted, stored = canonical(wanted), canonical(stored)
    missing = "<absent>"
    return [f"{key} (this run {json.dumps(wanted.get(key, missing))}, stored {json.dumps(stored.get(key, missing))})"
            for key in sorted(set(wanted) | set(stored)) if wanted.get(key, missing) != stored.get(key, missing)]


def _fsync_folder(folder: Path):
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return  # some file systems do not open folders; the rename is still atomic
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, write: Callable) -> None:
    """`write(file)` into a temporary file beside `path`, flush, fsync, rename over `path`."""
    fd, temp = tempfile.mkstemp(dir=path.parent, prefix=TEMP_PREFIX + path.name + ".")
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes it private; results are for reading
        with os.fdopen(fd, "wb") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def load_chunk(path: Path, manifest_digest: str, indices: np.ndarray) -> tuple[dict, str] | None:
    """A chunk file's (arrays, note) if it reads back whole and belongs to this manifest and these items."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except Exception:  # noqa: BLE001 -- truncated zip, bad CRC, garbage: any unreadable file is recomputed
        return None
    try:
        if str(arrays.pop(_DIGEST_KEY)) != manifest_digest or not np.array_equal(arrays.pop(_INDICES_KEY), indices):
            return None
        note = str(arrays.pop(_NOTE_KEY))
    except KeyError:
        return None
    if not arrays or any(value.ndim == 0 or value.shape[0] != len(indices) for value in arrays.values()):
        return None
    return arrays, note


class Sweep:
    """An opened sweep folder (see `open_sweep`); holds the folder's lock until `close()`."""

    def __init__(self, folder: Path, manifest: dict, items: int, chunk_size: int, lock_fd: int,
                 code_changes: tuple = ()):
        self.folder, self.manifest, self.items, self.chunk_size = folder, manifest, items, chunk_size
        self.digest = digest(manifest)
        self._lock_fd = lock_fd
        self.code_changes = tuple(code_changes)  # files changed since the finished chunks (allowed resumes only)

    @property
    def name(self) -> str:
        return self.folder.name

    @property
    def num_chunks(self) -> int:
        return -(-self.items // self.chunk_size)

    def chunk_items(self, chunk: int) -> np.ndarray:
        """The real item indices of chunk `chunk` (the last chunk may hold fewer than `chunk_size`)."""
        return chunk_items(self.items, self.chunk_size, chunk)

    def padded_items(self, chunk: int) -> np.ndarray:
        """`chunk_items` padded to `chunk_size` by repeating the last item."""
        return padded_chunk_items(self.items, self.chunk_size, chunk)

    def chunk_path(self, chunk: int) -> Path:
        return self.folder / chunk_name(chunk)

    def finished(self) -> dict[int, tuple[dict, str]]:
        """Chunk -> (arrays, note) for every chunk whose file is whole and belongs to this sweep."""
        found = {}
        for chunk in range(self.num_chunks):
            loaded = load_chunk(self.chunk_path(chunk), self.digest, self.chunk_items(chunk))
            if loaded is not None:
                found[chunk] = loaded
        return found

    def _save(self, chunk: int, arrays: dict, note: str):
        payload = dict(arrays)
        payload.update({_DIGEST_KEY: np.asarray(self.digest), _INDICES_KEY: self.chunk_items(chunk),
                        _NOTE_KEY: np.asarray(note)})
        atomic_write_bytes(self.chunk_path(chunk), lambda file: np.savez(file, **payload))

    def run(self, compute_chunk: Callable[[np.ndarray], dict], *, note: str = "", progress: bool = True,
            description: str | None = None) -> SweepResult:
        """Every item's arrays: finished chunks loaded, the others computed by `compute_chunk(padded indices)`,
        which returns a dict of arrays with `chunk_size` rows (one per padded index). A progress bar (stderr)
        counts chunks."""
        if self._lock_fd is None:
            raise RuntimeError(f"sweep {self.folder} is closed")
        done = self.finished()
        parts: dict[int, tuple[dict, str]] = dict(done)
        compute_s = 0.0
        bar = tqdm(total=self.num_chunks, initial=len(done), desc=description or self.name, unit="chunk",
                   disable=not progress, dynamic_ncols=True)
        try:
            for chunk in range(self.num_chunks):
                if chunk in parts:
                    continue
                started = time.perf_counter()
                raw = compute_chunk(self.padded_items(chunk))
                compute_s += time.perf_counter() - started
                arrays = self._validated(chunk, raw)
                self._save(chunk, arrays, note)
                parts[chunk] = (arrays, note)
                bar.update(1)
        finally:
            bar.close()
        return SweepResult(outcomes=self._concatenate(parts), loaded_chunks=len(done),
                           computed_chunks=self.num_chunks - len(done), compute_s=compute_s,
                           notes=tuple(parts[chunk][1] for chunk in range(self.num_chunks)))

    def _validated(self, chunk: int, raw) -> dict:
        if not isinstance(raw, dict) or not raw:
            raise TypeError(f"the chunk function must return a non-empty dict of arrays, got {type(raw).__name__}")
        count = len(self.chunk_items(chunk))
        arrays = {}
        for key, value in raw.items():
            if key in (_DIGEST_KEY, _INDICES_KEY, _NOTE_KEY):
                raise ValueError(f"the chunk function returned the reserved field {key!r}")
            value = np.asarray(value)
            if value.ndim == 0 or value.shape[0] != self.chunk_size:
                raise ValueError(f"the chunk function's field {key!r} must have {self.chunk_size} rows (one per "
                                 f"padded item), got shape {value.shape}")
            arrays[key] = value[:count]
        return arrays

    def _concatenate(self, parts: dict) -> dict:
        fields = {key: value.dtype for key, value in parts[0][0].items()}
        for chunk in range(self.num_chunks):
            arrays = parts[chunk][0]
            if {key: value.dtype for key, value in arrays.items()} != fields:
                raise ValueError(f"{self.chunk_path(chunk)} holds other fields than chunk 0 (the code changed "
                                 "without the manifest): rerun with --fresh")
        return {key: np.concatenate([parts[chunk][0][key] for chunk in range(self.num_chunks)]) for key in fields}

    def close(self):
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _remove_sweep_files(folder: Path):
    """--fresh: the manifest, every chunk file and every leftover temporary file (nothing else)."""
    for path in folder.iterdir():
        if path.name == MANIFEST_NAME or CHUNK_FILE.match(path.name) or path.name.startswith(TEMP_PREFIX):
            path.unlink()


def open_sweep(out_dir, name: str, manifest: dict, *, items: int, chunk_size: int, fresh: bool = False,
               code: dict | None = None, allow_code_change: bool = False) -> Sweep:
    """Open (or start) the sweep `<out_dir>/<name>/` for `manifest`; checks everything before any work.

    A stored manifest that differs raises `SweepMismatch` naming the fields; `fresh=True` deletes the old
    manifest and chunks first. `code` (`code_digest()`) is recorded; a stored sweep whose code digest
    differs raises `SweepCodeChanged` naming the files, unless `allow_code_change`. Raises `SweepBusy` if
    another process holds the sweep.
    """
    if not (isinstance(name, str) and _NAME.match(name)):
        raise ValueError(f"sweep name must be letters, digits, '_', '-' or '.', got {name!r}")
    if not (isinstance(items, int) and items >= 1):
        raise ValueError(f"sweep items must be an integer >= 1, got {items!r}")
    if not (isinstance(chunk_size, int) and chunk_size >= 1):
        raise ValueError(f"sweep chunk_size must be an integer >= 1, got {chunk_size!r}")
    if not isinstance(manifest, dict):
        raise TypeError(f"manifest must be a dict, got {type(manifest).__name__}")
    clash = [key for key in _RESERVED if key in manifest]
    if clash:
        raise ValueError(f"manifest fields {clash} are the sweep engine's own")
    try:
        full = canonical(dict(manifest, sweep_items=items, sweep_chunk_size=chunk_size,
                              **({_CODE_KEY: code} if code is not None else {})))
    except (TypeError, ValueError) as error:
        raise ValueError(f"manifest must be JSON-serialisable: {error}") from None
    folder = Path(out_dir) / name
    folder.mkdir(parents=True, exist_ok=True)
    lock_fd = os.open(folder / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(lock_fd)
        raise SweepBusy(f"another process is running the sweep in {str(folder)!r}; wait for it or use another "
                        "--out") from None
    try:
        if fresh:
            _remove_sweep_files(folder)
        code_changes = ()
        if (folder / MANIFEST_NAME).exists():
            stored = read_manifest(folder)
            settings_only = lambda m: {k: v for k, v in m.items() if k != _CODE_KEY}  # noqa: E731
            differences = manifest_differences(settings_only(full), settings_only(stored))
            if differences:
                raise SweepMismatch(f"the sweep in {str(folder)!r} was started with other settings: "
                                    + "; ".join(differences)
                                    + ". Use another --out, or --fresh to delete its chunks and start over.")
            if code is not None:
                code_changes = tuple(code_differences(full[_CODE_KEY], stored.get(_CODE_KEY, {})))
                if code_changes and not allow_code_change:
                    raise SweepCodeChanged(
                        f"the sweep in {str(folder)!r} was computed by other code: " + "; ".join(code_changes)
                        + ". Its finished chunks would mix with this code's: use another --out, --fresh to start "
                        "over, or --allow-code-change to resume anyway (the table then says so).")
                full = dict(full, **{_CODE_KEY: stored.get(_CODE_KEY, {})})  # the chunks' code stays on record
        else:
            text = json.dumps(full, sort_keys=True, indent=2) + "\n"
            atomic_write_bytes(folder / MANIFEST_NAME, lambda file: file.write(text.encode()))
        for path in folder.iterdir():  # a killed run's half-written files; we hold the lock, so none is live
            if path.name.startswith(TEMP_PREFIX):
                path.unlink(missing_ok=True)
    except BaseException:
        os.close(lock_fd)
        raise
    return Sweep(folder, full, items, chunk_size, lock_fd, code_changes)


def finished_item(folder, index: int) -> dict | None:
    """Item `index`'s stored arrays (one row each) if its chunk is finished, else None; needs no lock."""
    folder = Path(folder)
    stored = read_manifest(folder)
    items, chunk_size = stored["sweep_items"], stored["sweep_chunk_size"]
    if not 0 <= index < items:
        raise ValueError(f"item index must be in [0, {items}), got {index}")
    chunk = index // chunk_size
    loaded = load_chunk(folder / chunk_name(chunk), digest(stored), chunk_items(items, chunk_size, chunk))
    if loaded is None:
        return None
    return {key: value[index - chunk * chunk_size] for key, value in loaded[0].items()}
