"""``inhand validate``: check a dataset directory, one line per problem."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from eval.errors import DatasetError
from eval.sequence import ARRAY_FIELDS, check_arrays
from eval.store import Dataset, sha256_file


def validate_dataset(root: Path | str) -> list[str]:
    """All problems found in the dataset at ``root``; empty when it is sound."""
    try:
        ds = Dataset.open(root)
    except DatasetError as exc:
        return [str(exc)]
    problems: list[str] = []
    for name in ds.names:
        problems += _validate_sequence(ds, name)
    for split, names in ds.manifest.get("splits", {}).items():
        missing = sorted(set(names) - set(ds.names))
        if missing:
            problems.append(f"manifest.json: split {split!r} names unknown sequences {missing[:5]}")
    return problems


def _validate_sequence(ds: Dataset, name: str) -> list[str]:
    entry = ds.entry(name)
    path = ds.root / str(entry.get("file", ""))
    if not entry.get("file") or not path.is_file():
        return [f"{name}: file missing ({path})"]
    if sha256_file(path) != entry.get("sha256"):
        return [f"{name}: checksum mismatch ({path.name}; the file changed or is truncated)"]
    try:
        with h5py.File(path, "r") as f:
            arrays = {k: f[k][()] for k in ARRAY_FIELDS if k in f}
    except Exception as exc:  # h5py raises several types for damaged files
        return [f"{name}: unreadable HDF5 file {path.name} ({exc})"]
    problems = check_arrays(name, arrays)
    for key, spec in entry.get("arrays", {}).items():
        arr = arrays.get(key)
        if arr is None:
            problems.append(f"{name}/{key}: listed in the manifest but absent from the file")
        elif list(arr.shape) != spec["shape"] or str(arr.dtype) != spec["dtype"]:
            problems.append(f"{name}/{key}: file has {arr.shape} {arr.dtype}, manifest says "
                            f"{tuple(spec['shape'])} {spec['dtype']}")
    if "stamps" in arrays and np.asarray(arrays["stamps"]).shape[0] != entry.get("length"):
        problems.append(f"{name}: length {arrays['stamps'].shape[0]}, manifest says {entry.get('length')}")
    return problems
