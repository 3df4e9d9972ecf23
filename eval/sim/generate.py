"""Datasets from a preset: job list, per-sequence seeds, workers, splits (paper Sec. IV-A)."""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from eval.sim.catalog import ObjectSpec, SimError, load_catalog
from eval.sim.config import SimConfig
from eval.store import SEQ_DIR, Dataset, write_sequence_file

KINDS = ("translation", "rotation", "combined")


@dataclass(frozen=True)
class Job:
    name: str
    object: str
    kind: str
    index: int
    train: bool


def plan(cfg: SimConfig, catalog: dict[str, ObjectSpec]) -> list[Job]:
    """All sequences of ``cfg`` in a fixed order. Small objects get rotations only (paper); the
    first ``train_counts[kind]`` motions of each kind of a known object are for training."""
    names = cfg.objects if cfg.objects is not None else sorted(catalog)
    missing = [n for n in names if n not in catalog]
    if missing:
        raise SimError(f"objects {missing}: not in the catalog (has {sorted(catalog)})")
    jobs = []
    for obj in names:
        spec = catalog[obj]
        for kind, count in cfg.motion.counts.items():
            if spec.small and kind in ("translation", "combined"):
                continue
            for i in range(count):
                train = spec.known and not cfg.motion.long and i < cfg.motion.train_counts.get(kind, 0)
                jobs.append(Job(f"{obj}_{kind}_{i:02d}", obj, kind, i, train))
    return jobs


def splits(jobs: list[Job], catalog: dict[str, ObjectSpec], *, long: bool) -> dict[str, list[str]]:
    """``train``, ``eval_known``, ``eval_unknown`` and ``eval`` (= both eval splits)."""
    if long:
        return {"eval": [j.name for j in jobs]}
    known = [j.name for j in jobs if catalog[j.object].known and not j.train]
    unknown = [j.name for j in jobs if not catalog[j.object].known]
    return {"train": [j.name for j in jobs if j.train], "eval_known": known,
            "eval_unknown": unknown, "eval": known + unknown}


_STATE: dict[str, Any] = {}


def _init(cfg: SimConfig, catalog: dict[str, ObjectSpec], folder: str) -> None:
    _STATE.update(cfg=cfg, catalog=catalog, folder=Path(folder))


def _run(item: tuple[Job, np.random.SeedSequence]) -> tuple[str, dict[str, Any]]:
    from eval.sim.scene import simulate_sequence

    job, seed = item
    seq = simulate_sequence(spec=_STATE["catalog"][job.object], kind=job.kind, index=job.index,
                            seed=seed, cfg=_STATE["cfg"], name=job.name)
    return job.name, write_sequence_file(_STATE["folder"], seq)


def generate(cfg: SimConfig, out: Path | str, *, seed: int, workers: int = 1,
             progress: Callable[[int], Any] | None = None) -> Dataset:
    """Write the dataset of ``cfg`` to ``out``; sequence ``k`` draws from the k-th child of
    ``SeedSequence(seed)``, so the result does not depend on ``workers``."""
    catalog = load_catalog(cfg.extra_objects)
    jobs = plan(cfg, catalog)
    seeds = np.random.SeedSequence(seed).spawn(len(jobs))
    ds = Dataset.create(out, attrs={"generator": {"config": cfg.model_dump(mode="json"),
                                                  "seed": seed, "workers": workers}})
    folder = str(Path(out) / SEQ_DIR)
    entries: dict[str, dict[str, Any]] = {}
    items = list(zip(jobs, seeds))
    if workers <= 1:
        _init(cfg, catalog, folder)
        results = map(_run, items)
        pool = None
    else:
        pool = mp.get_context("fork").Pool(workers, initializer=_init, initargs=(cfg, catalog, folder))
        results = pool.imap(_run, items)
    try:
        for name, entry in results:
            entries[name] = entry
            if progress:
                progress(1)
            if len(entries) % 64 == 0:
                ds.add_entries(entries)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    ds.add_entries(entries)
    ds.set_splits(splits(jobs, catalog, long=cfg.motion.long))
    return ds
