"""On-disk dataset: a directory with ``manifest.json`` and one HDF5 file per sequence.

Why HDF5: one self-describing file per sequence (easy to checksum, copy and rename atomically),
chunked gzip datasets that h5py reads window by window without loading the sequence, and a
format that MATLAB, C++ and every Python stack read. zarr would be a directory tree per
sequence, which makes atomic replacement and checksums harder; npz cannot read partially.

Atomicity: a sequence is written to a temporary file, fsynced and renamed to a name that
carries its checksum; only then is the manifest (itself written to a temporary file and
renamed) pointed at it, and an older file of the same sequence deleted. A writer killed at any
moment leaves the old manifest with its old files, or the new one, never a listed half file.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterable, Mapping

import h5py
import numpy as np

from common.atomic import atomic_write_text  # noqa: F401  (re-exported: callers import it from here)

from eval.errors import DatasetError
from eval.sequence import ARRAY_FIELDS, Sequence

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
SEQ_DIR = "sequences"
_CHUNK_T = 16


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def write_sequence_file(folder: Path, seq: Sequence) -> dict[str, Any]:
    """Write ``seq`` into ``folder`` atomically; return its manifest entry (file, checksum, …)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{seq.name}-", suffix=".h5", dir=folder)
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            for key, arr in seq.arrays().items():
                arr = np.ascontiguousarray(arr)
                chunks = (min(_CHUNK_T, arr.shape[0]),) + arr.shape[1:] if arr.ndim > 1 else None
                f.create_dataset(key, data=arr, chunks=chunks,
                                 compression="gzip" if arr.ndim > 2 else None,
                                 compression_opts=3 if arr.ndim > 2 else None)
            f.create_dataset("pregrasp_pose", data=np.asarray(seq.pregrasp_pose, np.float64))
            f.create_dataset("pregrasp_cov", data=np.asarray(seq.pregrasp_cov, np.float64))
            f.attrs["name"] = seq.name
            f.attrs["meta"] = json.dumps(_jsonable(seq.meta))
            f.attrs["schema_version"] = SCHEMA_VERSION
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        digest = sha256_file(Path(tmp))
        final = folder / f"{seq.name}.{digest[:12]}.h5"
        os.replace(tmp, final)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    arrays = {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in seq.arrays().items()}
    return {"file": f"{SEQ_DIR}/{final.name}", "sha256": digest, "length": seq.length,
            "arrays": arrays, "meta": _jsonable(seq.meta)}


class Dataset:
    """A dataset directory. Opening reads only the manifest; frames are read on demand."""

    def __init__(self, root: Path | str, manifest: dict[str, Any]):
        self.root = Path(root)
        self.manifest = manifest

    # -- creation and update ------------------------------------------------------------
    @classmethod
    def create(cls, root: Path | str, *, attrs: Mapping[str, Any] | None = None,
               exist_ok: bool = False) -> "Dataset":
        root = Path(root)
        if (root / MANIFEST).exists():
            if not exist_ok:
                raise DatasetError(f"{root}: a dataset already exists here (manifest.json)")
            return cls.open(root)
        manifest = {"format": "inhand-dataset", "schema_version": SCHEMA_VERSION,
                    "attrs": _jsonable(dict(attrs or {})), "splits": {}, "sequences": {}}
        atomic_write_text(root / MANIFEST, json.dumps(manifest, indent=1))
        return cls(root, manifest)

    @classmethod
    def open(cls, root: Path | str) -> "Dataset":
        root = Path(root)
        path = root / MANIFEST
        if not path.is_file():
            raise DatasetError(f"{path}: no manifest.json (not an inhand dataset directory)")
        try:
            manifest = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DatasetError(f"{path}: manifest is not valid JSON ({exc})") from None
        if not isinstance(manifest, dict) or manifest.get("format") != "inhand-dataset":
            raise DatasetError(f"{path}: field 'format' must be 'inhand-dataset'")
        if manifest.get("schema_version") != SCHEMA_VERSION:
            raise DatasetError(f"{path}: field 'schema_version' is "
                               f"{manifest.get('schema_version')!r}, expected {SCHEMA_VERSION}")
        if not isinstance(manifest.get("sequences"), dict):
            raise DatasetError(f"{path}: field 'sequences' must be an object")
        return cls(root, manifest)

    def _save(self) -> None:
        atomic_write_text(self.root / MANIFEST, json.dumps(self.manifest, indent=1))

    def add(self, seq: Sequence) -> None:
        """Write one sequence (replacing one of the same name) and list it in the manifest."""
        self.add_entries({seq.name: write_sequence_file(self.root / SEQ_DIR, seq)})

    def add_entries(self, entries: Mapping[str, dict[str, Any]]) -> None:
        """List sequence files already written by :func:`write_sequence_file` (e.g. by workers)."""
        old = [self.manifest["sequences"][n]["file"] for n in entries
               if n in self.manifest["sequences"]]
        self.manifest["sequences"].update(entries)
        self._save()
        for rel in old:  # only after the manifest no longer lists them
            if rel not in {e["file"] for e in entries.values()}:
                (self.root / rel).unlink(missing_ok=True)

    def set_splits(self, splits: Mapping[str, Iterable[str]]) -> None:
        unknown = {n for names in splits.values() for n in names} - set(self.names)
        if unknown:
            raise DatasetError(f"{self.root}: splits name unknown sequences {sorted(unknown)[:5]}")
        self.manifest["splits"] = {k: list(v) for k, v in splits.items()}
        self._save()

    def set_attrs(self, **attrs: Any) -> None:
        self.manifest["attrs"].update(_jsonable(attrs))
        self._save()

    # -- reading --------------------------------------------------------------------------
    @property
    def names(self) -> list[str]:
        return list(self.manifest["sequences"])

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.manifest.get("attrs", {}))

    def split(self, split: str) -> list[str]:
        splits = self.manifest.get("splits", {})
        if split not in splits:
            raise DatasetError(f"{self.root / MANIFEST}: no split {split!r} "
                               f"(has {sorted(splits)})")
        return list(splits[split])

    def entry(self, name: str) -> dict[str, Any]:
        try:
            return self.manifest["sequences"][name]
        except KeyError:
            raise DatasetError(f"{self.root}: no sequence {name!r}") from None

    def meta(self, name: str) -> dict[str, Any]:
        return dict(self.entry(name).get("meta", {}))

    def length(self, name: str) -> int:
        return int(self.entry(name)["length"])

    def _h5(self, name: str) -> h5py.File:
        path = self.root / self.entry(name)["file"]
        try:
            return h5py.File(path, "r")
        except (OSError, FileNotFoundError) as exc:
            raise DatasetError(f"{path}: cannot open sequence file ({exc})") from None

    def window(self, name: str, i0: int, i1: int,
               fields: Iterable[str] = ("stamps", "camera", "tactile", "ground_truth")
               ) -> dict[str, np.ndarray]:
        """Steps ``i0:i1`` of the named array fields (absent ones are left out)."""
        with self._h5(name) as f:
            return {k: f[k][i0:i1] for k in fields if k in f}

    def load(self, name: str) -> Sequence:
        with self._h5(name) as f:
            arrays = {k: f[k][()] for k in ARRAY_FIELDS if k in f}
            return Sequence(name=name, **arrays, pregrasp_pose=f["pregrasp_pose"][()],
                            pregrasp_cov=f["pregrasp_cov"][()], meta=json.loads(f.attrs["meta"]))

    def __iter__(self):
        return (self.load(n) for n in self.names)

    def __len__(self) -> int:
        return len(self.manifest["sequences"])
