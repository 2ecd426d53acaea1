"""A synthetic dataset on disk: one compressed .npz per sample plus a manifest.

    DIR/manifest.json           generator version, seed, parameters, motion clips, splits
    DIR/samples/000123.npz      sample 123 (written to a temp name, then renamed)

The manifest and the command line fix every sample, so a dataset is reproducible from
its command alone, and a run that stops (Ctrl-C, a crash, a dead worker) resumes where
it was: finished samples are kept and half-written ones never appear.

Samples are made on a Dask cluster: a LocalCluster of worker processes by default, or
the cluster at `scheduler` (the same code path for both).
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from ..io import atomic_write
from .sample import DEFAULTS, GENERATOR_VERSION, MOTIONS, make_sample

SPLIT_EVERY = 20  # index % 20 == 0: test, == 1: val, else train (5 % / 5 % / 90 %)


class DatasetError(ValueError):
    """A dataset folder that does not match the command (another seed or parameters)."""


def split_of(index: int) -> str:
    return {0: "test", 1: "val"}.get(index % SPLIT_EVERY, "train")


def sample_path(out: Path, index: int) -> Path:
    return Path(out) / "samples" / f"{index:06d}.npz"


def write_sample(out: str, seed: int, index: int, params: dict, motions: str) -> str:
    """Make one sample and write it atomically; returns its path. Runs on a worker."""
    path = sample_path(Path(out), index)
    if path.exists():
        return str(path)
    arrays = make_sample(seed, index, params, motions=Path(motions))
    with atomic_write(path) as file:
        np.savez_compressed(file, **arrays)
    return str(path)


def _write_one(index, out, seed, params, motions):
    return write_sample(out, seed, index, params, motions)


def manifest_for(n: int, seed: int, params: dict, motions: Path) -> dict:
    clips = sorted(Path(motions).glob("*.bvh")) if Path(motions).is_dir() else []
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in clips)).hexdigest()[:16]
    return {
        "format": "scanrig.synth/1", "generator": GENERATOR_VERSION, "seed": seed, "n": n,
        "params": {**DEFAULTS, **params},
        "motions": {"clips": [p.name for p in clips], "sha256_16": digest},
        "splits": {"rule": f"index % {SPLIT_EVERY}: 0 test, 1 val, else train",
                   "counts": {s: sum(split_of(i) == s for i in range(n)) for s in ("train", "val", "test")}},
        "command": f"scanrig synth --n {n} --seed {seed} --out DIR" + _options(params),
    }


def _options(params: dict) -> str:
    """The command-line options that give these non-default parameters."""
    options = f" --clips {','.join(params['clips'])}" if params.get("clips") else ""
    options += f" --mocap-share {params['mocap_share']}" if "mocap_share" in params else ""
    if params.get("input_kinds"):
        options += " --input-kinds " + ",".join(f"{k}:{v}" for k, v in params["input_kinds"].items())
    return options


def synthesize(out, n: int, seed: int, *, workers: int = 2, scheduler: str | None = None,
               params: dict | None = None, motions=MOTIONS, progress: bool = True) -> dict:
    """Make samples 0..n-1 in `out` that are not there yet.

    Returns a summary: made, skipped (already there), failed (index -> reason).
    workers = 0 makes them in this process (no cluster).
    """
    out = Path(out)
    params = dict(params or {})
    manifest = manifest_for(n, seed, params, Path(motions))
    manifest_path = out / "manifest.json"
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        for key in ("generator", "seed", "params", "motions"):
            if old.get(key) != manifest[key]:
                raise DatasetError(f"{out} holds a dataset with another {key} "
                                   f"({old.get(key)!r}); use a new folder")
        manifest["n"] = max(n, old.get("n", 0))
    (out / "samples").mkdir(parents=True, exist_ok=True)
    with atomic_write(manifest_path, "w") as file:
        json.dump(manifest, file, indent=1)
    pending = [i for i in range(n) if not sample_path(out, i).exists()]
    summary = {"made": 0, "skipped": n - len(pending), "failed": {}}
    if not pending:
        return summary
    bar = _progress(len(pending), progress)
    args = (str(out), seed)
    if workers == 0 and scheduler is None:
        for index in pending:
            try:
                write_sample(*args, index, params, str(motions))
                summary["made"] += 1
            except Exception as error:  # one bad sample never stops the run
                summary["failed"][index] = f"{type(error).__name__}: {error}"
            bar.update(1)
        bar.close()
        return summary
    from ..cluster import dask_client, map_unordered

    os.environ.setdefault("ANNY_CACHE_DIR", str(_anny_cache()))
    try:
        with dask_client(workers, scheduler) as client:
            for index, _, error in map_unordered(client, _write_one, pending, args[0], seed, params, str(motions)):
                if error is None:
                    summary["made"] += 1
                else:
                    summary["failed"][index] = f"{type(error).__name__}: {error}"
                bar.update(1)
    finally:
        bar.close()
    return summary


def _anny_cache():
    from .body import default_cache_dir
    return default_cache_dir()


def _progress(total, enabled):
    from tqdm import tqdm
    return tqdm(total=total, unit="sample", disable=not enabled, dynamic_ncols=True)


def load_sample(path, keys=None) -> dict:
    """A sample's arrays (meta decoded to a dict); only `keys` if given, since each
    array is decompressed when read."""
    with np.load(path, allow_pickle=False) as data:
        sample = {k: data[k] for k in (data.files if keys is None else keys)}
    if "meta" in sample:
        sample["meta"] = json.loads(str(sample["meta"]))
    if "units" in sample:
        sample["units"] = str(sample["units"])
    return sample
