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
import io
import json
import os
from pathlib import Path
from typing import Any, Iterable, Mapping

import h5py
import numpy as np

from common.atomic import atomic_write_bytes, atomic_write_text  # noqa: F401  (re-exported)

from eval.errors import DatasetError
from eval.paths import PathError, confined, safe_name
from eval.sequence import ARRAY_FIELDS, Sequence, check_prior_and_sensor

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
SEQ_DIR = "sequences"
_CHUNK_T = 16


#: sha256 of files already hashed, by (path, size, mtime_ns): a file that changes gets a new key
_DIGESTS: dict[tuple[str, int, int], str] = {}


def sha256_file(path: Path, *, cache: bool = False) -> str:
    """Streaming sha256 of ``path`` (1 MiB blocks); ``cache``: reuse a digest computed for the
    same path, size and modification time in this process (what verified reads do)."""
    st = os.stat(path)
    key = (str(Path(path).resolve()), st.st_size, st.st_mtime_ns)
    if cache and key in _DIGESTS:
        return _DIGESTS[key]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    _DIGESTS[key] = h.hexdigest()
    return _DIGESTS[key]


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    keys = [k for k, _ in pairs]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise DatasetError(f"duplicate key(s) {dup[:5]}")
    return dict(pairs)


def check_manifest(root: Path, manifest: dict[str, Any]) -> None:
    """Refuse unsafe sequence names, ``file`` entries outside ``root/sequences`` and malformed
    or repeated split entries (one :class:`DatasetError` / :class:`PathError` naming the field)."""
    where = root / MANIFEST
    for name, entry in manifest["sequences"].items():
        safe_name(name, field=f"{where}: sequences key")
        if not isinstance(entry, dict):
            raise DatasetError(f"{where}: field 'sequences.{name}' must be an object")
        n = entry.get("length")
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise DatasetError(f"{where}: field 'sequences.{name}.length' must be a "
                               f"non-negative integer, got {n!r}")
        rel = entry.get("file")
        field = f"{where}: field 'sequences.{name}.file'"
        confined(root, rel, field=field)
        if not str(rel).startswith(f"{SEQ_DIR}/") or str(rel).count("/") != 1:
            raise PathError(f"{field}: {rel!r} must name a file in {SEQ_DIR}/")
    splits = manifest.get("splits", {})
    if not isinstance(splits, dict):
        raise DatasetError(f"{where}: field 'splits' must be an object")
    for split, names in splits.items():
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise DatasetError(f"{where}: field 'splits.{split}' must be a list of names")
        if len(set(names)) != len(names):
            raise DatasetError(f"{where}: field 'splits.{split}' lists a sequence twice")
        unknown = sorted(set(names) - set(manifest["sequences"]))
        if unknown:  # what set_splits refuses to write
            raise DatasetError(f"{where}: field 'splits.{split}' names unknown sequence(s) "
                               f"{unknown[:5]}")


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


def _h5_image(seq: Sequence) -> bytes:
    """The bytes of ``seq``'s HDF5 file (chunked, gzip for frames), built in memory."""
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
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
    return buf.getvalue()


def write_sequence_file(folder: Path, seq: Sequence) -> dict[str, Any]:
    """Write ``seq`` into ``folder`` atomically; return its manifest entry (file, checksum, …)."""
    folder = Path(folder)
    safe_name(seq.name, field="sequence name")
    problems = check_prior_and_sensor(seq.name, pregrasp_pose=seq.pregrasp_pose,
                                      pregrasp_cov=seq.pregrasp_cov, meta=seq.meta,
                                      shapes={k: v.shape for k, v in seq.arrays().items()})
    if problems:  # what every read would refuse is never written
        raise DatasetError(problems[0])
    image = _h5_image(seq)
    digest = hashlib.sha256(image).hexdigest()
    final = folder / f"{seq.name}.{digest[:12]}.h5"
    # the file is built in memory and written by plain Python I/O: a full disk is then one
    # OSError (ENOSPC / EFBIG), never an HDF5 library failure that crashes the interpreter
    # when the half-written file's handles are freed (rc 139 seen before)
    atomic_write_bytes(final, image)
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
            manifest = json.loads(path.read_text(), object_pairs_hook=_no_duplicates)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DatasetError(f"{path}: manifest is not valid JSON ({exc})") from None
        except DatasetError as exc:
            raise DatasetError(f"{path}: {exc}") from None
        except OSError as exc:
            raise DatasetError(f"{path}: cannot read manifest ({exc.strerror})") from None
        if not isinstance(manifest, dict) or manifest.get("format") != "inhand-dataset":
            raise DatasetError(f"{path}: field 'format' must be 'inhand-dataset'")
        if manifest.get("schema_version") != SCHEMA_VERSION:
            raise DatasetError(f"{path}: field 'schema_version' is "
                               f"{manifest.get('schema_version')!r}, expected {SCHEMA_VERSION}")
        if not isinstance(manifest.get("sequences"), dict):
            raise DatasetError(f"{path}: field 'sequences' must be an object")
        check_manifest(root, manifest)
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
                confined(self.root, rel, field="old sequence file").unlink(missing_ok=True)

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

    def path(self, name: str) -> Path:
        """The sequence file of ``name`` (confined to ``root/sequences``)."""
        return confined(self.root, self.entry(name).get("file"), field=f"sequences.{name}.file")

    def verify(self, name: str) -> Path:
        """The sequence file of ``name`` after checking its sha256 against the manifest
        (streaming; cached per size and mtime, so repeated reads hash once)."""
        path = self.path(name)
        try:
            digest = sha256_file(path, cache=True)
        except OSError as exc:
            raise DatasetError(f"{path}: cannot read sequence file ({exc.strerror})") from None
        if digest != self.entry(name).get("sha256"):
            raise DatasetError(f"{path}: checksum mismatch (the file changed or is truncated; "
                               f"run inhand validate {self.root})")
        return path

    def _h5(self, name: str, *, verify: bool = True) -> h5py.File:
        path = self.verify(name) if verify else self.path(name)
        try:
            f = h5py.File(path, "r")
        except (OSError, FileNotFoundError) as exc:
            raise DatasetError(f"{path}: cannot open sequence file ({exc})") from None
        steps = f["stamps"].shape[0] if "stamps" in f else None
        if steps != self.entry(name).get("length"):  # readers size windows by the manifest
            f.close()
            raise DatasetError(f"{self.root / MANIFEST}: field 'sequences.{name}.length' is "
                               f"{self.entry(name).get('length')!r}, the file holds {steps} steps")
        return f

    def window(self, name: str, i0: int, i1: int,
               fields: Iterable[str] = ("stamps", "camera", "tactile", "ground_truth")
               ) -> dict[str, np.ndarray]:
        """Steps ``i0:i1`` of the named array fields (absent ones are left out)."""
        with self._h5(name) as f:
            try:
                out = {k: f[k][i0:i1] for k in fields if k in f}
            except Exception as exc:  # h5py raises several types for damaged chunks
                raise DatasetError(f"{f.filename}: unreadable data ({exc})") from None
        for key in ("stamps", "ground_truth", "gripper_poses"):
            if key in out and not np.all(np.isfinite(out[key])):
                raise DatasetError(f"{self.root}: {name}/{key}: NaN or inf in steps {i0}:{i1}")
        return out

    def load(self, name: str, *, verify: bool = True) -> Sequence:
        """The whole sequence, its checksum and values checked (finite ground truth and stamps,
        finite pre-grasp pose, SPD covariance, frame sizes as ``meta["sensor"]`` says)."""
        with self._h5(name, verify=verify) as f:
            try:
                arrays = {k: f[k][()] for k in ARRAY_FIELDS if k in f}
                prior = {"pregrasp_pose": f["pregrasp_pose"][()], "pregrasp_cov": f["pregrasp_cov"][()]}
                meta = json.loads(f.attrs["meta"])
            except Exception as exc:  # h5py raises several types for damaged files
                raise DatasetError(f"{f.filename}: unreadable sequence ({exc})") from None
        problems = check_prior_and_sensor(name, **prior, meta=meta,
                                          shapes={k: v.shape for k, v in arrays.items()})
        if problems:
            raise DatasetError(f"{self.root}: {problems[0]}")
        try:
            return Sequence(name=name, **arrays, **prior, meta=meta)
        except DatasetError as exc:
            raise DatasetError(f"{self.root}: {exc}") from None

    def __iter__(self):
        return (self.load(n) for n in self.names)

    def __len__(self) -> int:
        return len(self.manifest["sequences"])


def link_dataset(src: Path | str, dst: Path | str) -> None:
    """Seed an empty ``dst`` with the dataset at ``src``: its manifest copied, its sequence
    files hard-linked (copied across file systems). Sequence files are never modified in place
    (a new version gets a new checksum name), so linking is safe; what a staged update uses."""
    import shutil

    ds = Dataset.open(src)
    (Path(dst) / SEQ_DIR).mkdir(parents=True, exist_ok=True)
    for name in ds.names:
        path = ds.path(name)
        target = Path(dst) / ds.entry(name)["file"]
        try:
            os.link(path, target)
        except OSError:
            shutil.copy2(path, target)
    atomic_write_text(Path(dst) / MANIFEST, json.dumps(ds.manifest, indent=1))
