"""``inhand validate``: check a dataset directory, one line per problem.

Beyond what every verified read checks (:meth:`eval.store.Dataset.load`: checksum, finite
stamps and ground truth, finite pre-grasp pose, SPD covariance, frame sizes as the sensor
metadata says), validate refuses datasets with no sequences, zero-length sequences, shapes
that contradict the manifest, and (at open) duplicate ids, repeated split entries and paths
outside the dataset.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from eval.errors import EvalError
from eval.sequence import ARRAY_FIELDS, check_arrays, check_prior_and_sensor
from eval.store import Dataset, sha256_file


def validate_dataset(root: Path | str) -> list[str]:
    """All problems found in the dataset at ``root``; empty when it is sound."""
    try:
        ds = Dataset.open(root)
    except EvalError as exc:
        return [str(exc)]
    problems: list[str] = []
    if not ds.names:
        problems.append(f"{ds.root}/manifest.json: no sequences (an interrupted writer?)")
    for name in ds.names:
        problems += _validate_sequence(ds, name)
    for split, names in ds.manifest.get("splits", {}).items():
        missing = sorted(set(names) - set(ds.names))
        if missing:
            problems.append(f"manifest.json: split {split!r} names unknown sequences {missing[:5]}")
    return problems


def _read(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    with h5py.File(path, "r") as f:
        arrays = {k: f[k][()] for k in ARRAY_FIELDS if k in f}
        prior = {k: f[k][()] for k in ("pregrasp_pose", "pregrasp_cov") if k in f}
        prior["meta"] = json.loads(f.attrs.get("meta", "{}"))
    return arrays, prior


def _validate_sequence(ds: Dataset, name: str) -> list[str]:
    entry = ds.entry(name)
    path = ds.path(name)
    if not path.is_file():
        return [f"{name}: file missing ({path})"]
    if sha256_file(path) != entry.get("sha256"):
        return [f"{name}: checksum mismatch ({path.name}; the file changed or is truncated)"]
    try:
        arrays, prior = _read(path)
    except Exception as exc:  # h5py raises several types for damaged files
        return [f"{name}: unreadable HDF5 file {path.name} ({exc})"]
    if "stamps" in arrays and arrays["stamps"].shape[:1] == (0,):
        return [f"{name}: zero-length sequence (no steps)"]
    problems = check_arrays(name, arrays)
    if {"pregrasp_pose", "pregrasp_cov"} - set(prior):
        problems.append(f"{name}: pregrasp_pose / pregrasp_cov missing from {path.name}")
    else:
        problems += check_prior_and_sensor(name, **prior, shapes={k: v.shape for k, v in arrays.items()})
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
