"""Crash-safe persistence of finished units of work, so an interrupted run can be resumed.

Two layers:

* **Atomic writes** -- :func:`atomic_write_text`, :func:`atomic_write_json`, :func:`atomic_write_npz`.  The
  bytes go to a temporary file in the destination folder, are flushed and ``fsync``-ed, and the file is then
  renamed over the destination with :func:`os.replace` (atomic on POSIX and Windows), after which the folder
  itself is ``fsync``-ed.  A reader therefore sees either the old file or the complete new one, never a torn
  write, even if the process is killed (``SIGKILL``) or the machine loses power mid-write.

* **The checkpoint store** -- :class:`Checkpoint` keeps one record per *unit of work* (e.g. one multi-start
  of an optimiser), keyed by a unit id, in ``<folder>/checkpoints/``.  A unit is recorded as soon as it
  finishes.  The store carries a *fingerprint* of the run's settings: re-opening it with different settings
  raises :class:`~cardiac_nlp.errors.InputError`, so ``--resume`` never mixes results of two different runs.

On-disk layout (format 1)::

    <folder>/checkpoints/manifest.json      {"format": 1, "fingerprint": "<sha256>", "config": {...}}
    <folder>/checkpoints/unit-<id>.npz      numpy arrays of the unit's result (only if it has any)
    <folder>/checkpoints/unit-<id>.json     the unit's result; written last, so its presence commits the unit

A unit result may be any nesting of ``None``, ``bool``, ``int``, ``float``, ``str``, ``list``, ``tuple``,
``dict`` with ``str`` keys, numpy scalars and numpy arrays.  It is restored exactly: floats round-trip
through JSON bit for bit, arrays through NPZ keep their dtype and shape, tuples stay tuples.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import re
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from cardiac_nlp.errors import InputError

CHECKPOINT_DIRNAME = "checkpoints"
FORMAT_VERSION = 1
_MANIFEST = "manifest.json"
_UNIT_PREFIX = "unit-"
_SAFE_ID = re.compile(r"^[A-Za-z0-9_.-]{1,100}$")


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: permissions of written files: those of a plain ``open(path, "w")`` (temporary files start private)
FILE_MODE = 0o666 & ~_read_umask()


# ----------------------------------------------------------------------------------------------------------
# Atomic writes
# ----------------------------------------------------------------------------------------------------------

def fsync_dir(folder: Path) -> None:
    """Make a rename inside ``folder`` durable (no-op where directories cannot be opened, e.g. Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file + fsync + :func:`os.replace` + fsync of the folder)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        if hasattr(os, "fchmod"):
            os.fchmod(fd, FILE_MODE)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically (keys keep their insertion order)."""
    return atomic_write_text(path, json.dumps(obj, indent=indent) + "\n")


def atomic_write_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray]) -> Path:
    """Write the named ``arrays`` as an uncompressed ``.npz`` archive to ``path`` atomically."""
    buffer = io.BytesIO()
    np.savez(buffer, **{str(k): np.asarray(v) for k, v in arrays.items()})
    return atomic_write_bytes(path, buffer.getvalue())


# ----------------------------------------------------------------------------------------------------------
# Settings fingerprint
# ----------------------------------------------------------------------------------------------------------

def _canonical(value: Any) -> Any:
    """A JSON-able, order-independent stand-in for ``value`` used by :func:`fingerprint`."""
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, np.ndarray):
        return {"ndarray": value.tolist(), "dtype": str(value.dtype)}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)  # paths, enums, ...


def fingerprint(config: Mapping[str, Any]) -> str:
    """SHA-256 of the canonical JSON form of ``config`` (insensitive to key order)."""
    text = json.dumps(_canonical(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# ----------------------------------------------------------------------------------------------------------
# Result codec: JSON skeleton + NPZ arrays
# ----------------------------------------------------------------------------------------------------------

def _encode(value: Any, arrays: dict[str, np.ndarray], where: str) -> Any:
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.ndarray):
        key = f"a{len(arrays)}"
        arrays[key] = value
        return {"__ndarray__": key}
    if isinstance(value, np.generic):
        return _encode(value.item(), arrays, where)
    if isinstance(value, (int, float)):
        return value
    if isinstance(value, tuple):
        return {"__tuple__": [_encode(v, arrays, f"{where}[{i}]") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_encode(v, arrays, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise TypeError(f"checkpoint: dict key {k!r} at {where} is not a str")
            if k.startswith("__") and k.endswith("__"):
                raise TypeError(f"checkpoint: dict key {k!r} at {where} is reserved")
            out[k] = _encode(v, arrays, f"{where}.{k}")
        return out
    raise TypeError(f"checkpoint: cannot store a {type(value).__name__} at {where}; "
                    "use None/bool/int/float/str/list/tuple/dict/numpy values")


def _decode(value: Any, arrays: Mapping[str, np.ndarray]) -> Any:
    if isinstance(value, list):
        return [_decode(v, arrays) for v in value]
    if isinstance(value, dict):
        if set(value) == {"__ndarray__"}:
            return arrays[value["__ndarray__"]]
        if set(value) == {"__tuple__"}:
            return tuple(_decode(v, arrays) for v in value["__tuple__"])
        return {k: _decode(v, arrays) for k, v in value.items()}
    return value


# ----------------------------------------------------------------------------------------------------------
# The store
# ----------------------------------------------------------------------------------------------------------

def _unit_stem(unit_id: str) -> str:
    """File stem of a unit: the id itself when file-name safe, else a readable prefix plus a hash."""
    if _SAFE_ID.match(unit_id):
        return _UNIT_PREFIX + unit_id
    digest = hashlib.sha256(unit_id.encode("utf-8")).hexdigest()[:16]
    readable = re.sub(r"[^A-Za-z0-9_.-]+", "_", unit_id)[:40]
    return f"{_UNIT_PREFIX}{readable}-{digest}"


def has_checkpoint(folder: str | os.PathLike) -> bool:
    """True if ``folder`` holds a checkpoint store with at least one finished unit (work worth resuming)."""
    store = Path(folder) / CHECKPOINT_DIRNAME
    return store.is_dir() and any(store.glob(f"{_UNIT_PREFIX}*.json"))


class Checkpoint:
    """Store of finished units of work inside an output folder, tied to one set of run settings.

    ``Checkpoint(folder, config)`` opens (or creates) ``<folder>/checkpoints``.  ``config`` is a mapping of
    every setting that influences the results (not the number of workers, not the output path); its
    :func:`fingerprint` is stored in the manifest.  If the store already exists with another fingerprint,
    :class:`~cardiac_nlp.errors.InputError` names the settings that differ.

    Typical use (see :func:`cardiac_nlp.runtime.parallel.map_units`)::

        ckpt = Checkpoint(out_dir, config={"gauss_points": 40, "starts": 8})
        if "3" in ckpt:
            result = ckpt.load("3")
        else:
            result = solve(...)
            ckpt.save("3", result)
    """

    def __init__(self, folder: str | os.PathLike, config: Mapping[str, Any]):
        self.folder = Path(folder)
        self.path = self.folder / CHECKPOINT_DIRNAME
        self.config = dict(_canonical(dict(config)))
        self.fingerprint = fingerprint(config)
        manifest_path = self.path / _MANIFEST
        if manifest_path.is_file():
            self._check_manifest(manifest_path)
        else:
            self.path.mkdir(parents=True, exist_ok=True)
            atomic_write_json(manifest_path, {"format": FORMAT_VERSION, "fingerprint": self.fingerprint,
                                              "config": self.config})

    def _check_manifest(self, manifest_path: Path) -> None:
        try:
            manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
            stored_fp = manifest["fingerprint"]
            stored_config = manifest.get("config", {})
        except (ValueError, KeyError, TypeError) as exc:
            raise InputError(f"the checkpoint manifest is unreadable ({exc})", source=str(manifest_path),
                             fix="start a fresh run with --overwrite or another output folder") from None
        if stored_fp == self.fingerprint:
            return
        keys = sorted(set(stored_config) | set(self.config))
        differing = [k for k in keys if stored_config.get(k, "<unset>") != self.config.get(k, "<unset>")]
        detail = ", ".join(f"{k}: {stored_config.get(k, '<unset>')!r} -> {self.config.get(k, '<unset>')!r}"
                           for k in differing[:5]) or "settings differ"
        raise InputError(f"cannot resume: the existing checkpoint was written with different settings "
                         f"({detail})", source=str(self.folder),
                         fix="rerun with the original settings, or pass --overwrite / choose another --out "
                             "to start afresh")

    def _paths(self, unit_id: str) -> tuple[Path, Path]:
        stem = _unit_stem(str(unit_id))
        return self.path / f"{stem}.json", self.path / f"{stem}.npz"

    def __contains__(self, unit_id: object) -> bool:
        return self._paths(str(unit_id))[0].is_file()

    def completed(self) -> list[str]:
        """Ids of all recorded units (in file-name order)."""
        ids = []
        for path in sorted(self.path.glob(f"{_UNIT_PREFIX}*.json")):
            try:
                ids.append(str(json.loads(path.read_text(encoding="utf-8"))["id"]))
            except (ValueError, KeyError, TypeError):
                continue
        return ids

    def save(self, unit_id: str, result: Any) -> None:
        """Record the finished unit ``unit_id`` with its ``result`` (atomically; arrays first, JSON last)."""
        unit_id = str(unit_id)
        json_path, npz_path = self._paths(unit_id)
        arrays: dict[str, np.ndarray] = {}
        encoded = _encode(result, arrays, where=f"unit {unit_id}")
        if arrays:
            atomic_write_npz(npz_path, arrays)
        atomic_write_json(json_path, {"id": unit_id, "arrays": npz_path.name if arrays else None,
                                      "result": encoded}, indent=None)

    def load(self, unit_id: str) -> Any:
        """The recorded result of ``unit_id`` (``KeyError`` if it was never recorded)."""
        unit_id = str(unit_id)
        json_path, npz_path = self._paths(unit_id)
        try:
            record = json.loads(json_path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise KeyError(unit_id) from None
        arrays: dict[str, np.ndarray] = {}
        if record.get("arrays"):
            with np.load(self.path / record["arrays"], allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in npz.files}
        return _decode(record["result"], arrays)
