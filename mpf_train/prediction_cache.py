"""The predictors' samples over a split, written once, read by every fuser setting.

The fuser is 0.5 % of an evaluation's work: the predictors are the rest. One pass of
``experiment=evaluate`` with ``evaluation.prediction_cache`` set records, for every sample of
every evaluation episode (the padding excluded), in episode order:

- each predictor's ``N`` samples (``positions [S, N, T, 2]`` m, ``headings [S, N, T]`` rad) and
  its density over the first step (what the exact-likelihood metric scores: ``log_weights
  [S, C]``, ``means [S, C, 1, 2]``, ``covs [S, C', 1, 2, 2]``; required of the fused ones);
- the uniforms the random belief sampler thresholds ``[S, N]`` (drawn after the predictors with
  the batch's generator, so they do not depend on the fuser's settings);
- what the belief update and the metrics read: ``origin [S, 3]`` (world pose of the agent
  frame), ``current_state [S, 2]``, ``fut [S, T, 2]``, ``fut_mask [S, T]``, the identity
  ``recording, agent, t, episode, step [S]`` and, where the store knows it, ``lane_change [S]``
  (the agent changes lanes within the horizon: the scene table's column of that name).

:func:`evaluate_from_cache` then runs the fuser (the belief scan, the sampler, the static
mixture, every row's per-scene errors) on those arrays and returns the per-scene table that
rolling MPF over the episodes gives (the same numbers: ``tests/test_prediction_cache.py``), in
seconds. A cache is a folder of ``.npy`` files and ``meta.json`` (what it was made from: the
store, the split, the checkpoint, the predictors' configuration, the seed, N), published by one
rename once complete. A sweep of predictor parameters (the RH temperature) needs new samples:
:func:`cache_key` covers the predictors' configuration, so such a sweep builds a cache per job.

Which predictors are fused is not part of the samples: the module draws them in one order
(MPF's fused predictors, then the others, from one generator per batch), so a cache made with
``model.fused=[learned,rh]`` holds the samples a pass with ``[learned,rh,cv]`` draws (the same
order: learned, rh, cv), and :func:`evaluate_from_cache` fuses any of its predictors (the key
records the order, not the fused set; ``tests/test_prediction_cache.py``).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from models.batch import Prediction
from models.density import TrajectoryMixture
from mpf_train.metrics import SCENE_METRICS, displacement_errors

CACHE_VERSION = 2  # 2: every predictor's one-step density
IDENTITY = ("recording", "agent", "t", "episode", "step")


class CorruptCacheError(RuntimeError):
    """A prediction cache whose files are missing or disagree with its ``meta.json``."""


@dataclass
class PredictionCache:
    """The arrays of the module doc, by name: ``arrays["pred/<name>/positions"]`` etc."""

    arrays: dict[str, np.ndarray]
    meta: dict
    #: what :func:`evaluate_from_cache` computes that no fuser setting changes (the layout, the
    #: predictors' own rows, the static mixture's for one sampler and prior), kept for the next call
    memo: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def names(self) -> list[str]:
        return list(self.meta["predictors"])

    @property
    def fused(self) -> list[str]:
        return list(self.meta["fused"])

    def __len__(self) -> int:
        return int(len(self.arrays["episode"]))


# ---------------------------------------------------------------------- recording (MPFModule)
def batch_arrays(batch, predictions: dict[str, Prediction], fused: list[str], uniforms: torch.Tensor | None
                 ) -> dict[str, np.ndarray]:
    """The cache's arrays for the valid steps of one ``EpisodeBatch`` ``[B, W]`` and every
    predictor's samples for it (``predictions``, batch shape ``[B, W]``) with their one-step
    density (required of the ``fused`` ones)."""
    mask = batch.mask
    B, W = mask.shape
    s = batch.samples
    out = {
        "recording": s.recording[mask], "agent": s.agent[mask], "t": s.t[mask],
        "episode": batch.episode[:, None].expand(B, W)[mask],
        "step": torch.arange(W, device=mask.device).expand(B, W)[mask],
        "origin": s.origin[mask], "current_state": s.current_state[..., :2][mask],
        "fut": s.fut[..., :2][mask], "fut_mask": s.fut_mask[mask],
    }
    if s.lane_change is not None:  # ground truth for the evaluation's lane-change slice
        out["lane_change"] = s.lane_change[mask]
    for name, p in predictions.items():
        out[f"pred/{name}/positions"] = p.positions[mask]
        out[f"pred/{name}/headings"] = p.headings[mask]
        if name in fused and p.density is None:
            raise ValueError(f"prediction cache: the fused predictor {name!r} came without its one-step density")
        if p.density is not None:
            d = p.density.first_steps(1)
            covs = d.covs.expand(B, W, *d.covs.shape[-4:]) if d.covs.dim() > 4 else d.covs.expand(B, W, *d.covs.shape)
            out[f"density/{name}/log_weights"] = d.log_weights[mask]
            out[f"density/{name}/means"] = d.means[mask]
            out[f"density/{name}/covs"] = covs[mask]
    if uniforms is not None:
        out["uniforms"] = uniforms[mask]
    return {k: v.detach().cpu().numpy() for k, v in out.items()}


def concat(chunks: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}


# ---------------------------------------------------------------------- files
def cache_key(parts: dict) -> str:
    """A short hash of what the samples depend on (JSON of ``parts``)."""
    text = json.dumps({"version": CACHE_VERSION, **parts}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save(cache: PredictionCache, path: str | Path) -> Path:
    """Write ``cache`` as a folder at ``path``: every array, then ``meta.json`` (shapes and
    dtypes), into a temporary folder renamed into place (a half-written cache is never read)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    files = {}
    for name, value in cache.arrays.items():
        fname = name.replace("/", "__") + ".npy"
        np.save(tmp / fname, np.ascontiguousarray(value), allow_pickle=False)
        files[name] = {"file": fname, "shape": list(value.shape), "dtype": str(value.dtype)}
    meta = {**cache.meta, "files": files, "cache_version": CACHE_VERSION}
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
    for f in tmp.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())
    if path.exists():  # another process published the same cache first
        shutil.rmtree(tmp)
        return path
    os.replace(tmp, path)
    return path


def load(path: str | Path) -> PredictionCache:
    """Open a cache folder (arrays memory-mapped); :class:`CorruptCacheError` naming the file
    when one is missing or its shape or dtype disagrees with ``meta.json``."""
    path = Path(path)
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CorruptCacheError(f"prediction cache {path}: meta.json unreadable ({err})") from err
    if meta.get("cache_version") != CACHE_VERSION:
        raise CorruptCacheError(f"prediction cache {path}: version {meta.get('cache_version')}, expected {CACHE_VERSION}")
    arrays = {}
    for name, spec in meta["files"].items():
        f = path / spec["file"]
        try:
            a = np.load(f, allow_pickle=False)  # read whole: tensors made from it stay writable
        except (OSError, ValueError) as err:
            raise CorruptCacheError(f"prediction cache {path}: {spec['file']} unreadable ({err})") from err
        if list(a.shape) != spec["shape"] or str(a.dtype) != spec["dtype"]:
            raise CorruptCacheError(f"prediction cache {path}: {spec['file']} is {a.dtype}{list(a.shape)}, "
                                    f"meta.json says {spec['dtype']}{spec['shape']}")
        arrays[name] = a
    return PredictionCache(arrays, {k: v for k, v in meta.items() if k != "files"})


_OPEN: dict = {}  # the cache opened last in this process: {"key": (path, fingerprint), "cache": PredictionCache}


def _fingerprint(path: Path) -> tuple:
    st = (path / "meta.json").stat()
    return (st.st_ino, st.st_mtime_ns, st.st_size)


def open_cached(path: str | Path) -> PredictionCache:
    """:func:`load`, keeping the cache opened last in this process (with its :attr:`PredictionCache.memo`)
    for the next call on the same folder: the jobs of a multirun run in one process, so the
    second and later jobs of a sweep neither read the arrays again nor recompute what no fuser
    setting changes. A published cache folder is never written again (a rebuild removes and
    republishes it: another ``meta.json``), so the folder and its ``meta.json``'s inode, time and
    size identify the arrays; one cache is kept (the last one), so memory stays one cache's."""
    path = Path(path).resolve()
    key = (str(path), _fingerprint(path))
    if _OPEN.get("key") != key:
        _OPEN.clear()  # free the previous cache before reading the next one
        _OPEN.update(key=key, cache=load(path))
    return _OPEN["cache"]


def forget_open() -> None:
    """Drop the cache :func:`open_cached` keeps."""
    _OPEN.clear()


# ---------------------------------------------------------------------- evaluation
@dataclass
class _Steps:
    """What :meth:`models.fusion.MPF.fuse_episode` reads of the samples ``[R, W]``."""

    current_state: torch.Tensor
    origin: torch.Tensor
    t: torch.Tensor
    agent: torch.Tensor
    recording: torch.Tensor


@dataclass
class _Episodes:
    samples: _Steps
    mask: torch.Tensor


@dataclass
class _Future:
    fut: torch.Tensor
    fut_mask: torch.Tensor


def _layout(episode: np.ndarray, step: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """``index [R, W]`` into the cache's rows (a padded step repeats its episode's last row)
    and ``mask [R, W]``, for rows sorted by (episode, step) with steps ``0..len-1``."""
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    lengths = np.diff(np.r_[starts, len(episode)])
    if (step != np.arange(len(step)) - np.repeat(starts, lengths)).any():
        raise CorruptCacheError("prediction cache: rows are not whole episodes in step order")
    W = int(lengths.max())
    w = np.arange(W)
    mask = w[None] < lengths[:, None]
    index = starts[:, None] + np.minimum(w[None], lengths[:, None] - 1)
    return torch.from_numpy(index), torch.from_numpy(mask)


def _prediction(cache: PredictionCache, name: str, index: torch.Tensor, with_density: bool) -> Prediction:
    a = cache.arrays
    pos = torch.from_numpy(np.asarray(a[f"pred/{name}/positions"]))[index]
    head = torch.from_numpy(np.asarray(a[f"pred/{name}/headings"]))[index]
    density = None
    if with_density:
        density = TrajectoryMixture(torch.from_numpy(np.asarray(a[f"density/{name}/log_weights"]))[index],
                                    torch.from_numpy(np.asarray(a[f"density/{name}/means"]))[index],
                                    torch.from_numpy(np.asarray(a[f"density/{name}/covs"]))[index])
    return Prediction(pos, head, None, density)


def evaluate_from_cache(cache: PredictionCache, mpf, static_mixture: bool = True) -> dict[str, np.ndarray]:
    """The per-scene table (the columns ``MPFModule.scene_table`` has: identity, every row's
    ADE / FDE / minADE / minFDE, MPF's belief and counts, ``updated``, ``nan_gamma``) of the
    fuser of ``mpf`` (an :class:`models.fusion.MPF` over any of the cache's predictors, in its
    own order) on the cached samples."""
    fused = list(mpf.names)
    if missing := [n for n in fused if n not in cache.names]:
        raise ValueError(f"evaluate_from_cache: MPF fuses {missing}, which the cache does not hold (it has {cache.names})")
    if mpf.fuser.performance_metric.needs_density and (
            no_density := [n for n in fused if f"density/{n}/log_weights" not in cache.arrays]):
        raise ValueError(f"evaluate_from_cache: {type(mpf.fuser.performance_metric).__name__} needs the one-step density "
                         f"of {no_density}, which this cache does not hold (made before densities were kept for every predictor)")
    if int(mpf.num_samples) != int(cache.meta["num_samples"]):
        raise ValueError(f"evaluate_from_cache: N = {mpf.num_samples}, the cache holds N = {cache.meta['num_samples']}")
    if mpf.fuser.sampler == "random" and "uniforms" not in cache.arrays:
        raise ValueError("evaluate_from_cache: the random sampler needs the uniforms; this cache was made with the rounded one")
    a, memo = cache.arrays, cache.memo
    if "layout" not in memo:
        index, mask = _layout(np.asarray(a["episode"]), np.asarray(a["step"]))
        ids = {k: torch.from_numpy(np.asarray(a[k]))[index] for k in ("t", "agent", "recording")}
        steps = _Steps(torch.from_numpy(np.asarray(a["current_state"]))[index], torch.from_numpy(np.asarray(a["origin"]))[index],
                       ids["t"], ids["agent"], ids["recording"])
        uniforms = torch.from_numpy(np.asarray(a["uniforms"]))[index] if "uniforms" in a else None
        fut_mask = torch.from_numpy(np.asarray(a["fut_mask"]))
        memo["layout"] = (index, mask, steps, uniforms, _Future(torch.from_numpy(np.asarray(a["fut"])), fut_mask),
                          fut_mask.any(-1).numpy())
    index, mask, steps, uniforms, truth, valid = memo["layout"]
    needs_density = bool(mpf.fuser.performance_metric.needs_density)
    if ("predictions", needs_density, tuple(fused)) not in memo:
        memo[("predictions", needs_density, tuple(fused))] = {n: _prediction(cache, n, index, needs_density) for n in fused}
    predictions = memo[("predictions", needs_density, tuple(fused))]
    flat = mask.reshape(-1)

    def columns(row: str, prediction: Prediction) -> dict[str, np.ndarray]:
        errors = displacement_errors(prediction, truth)
        return {f"{row}/{key}": errors[key].numpy()[valid] for key in SCENE_METRICS}

    if "predictor_rows" not in memo:  # every predictor's own row: no fuser setting changes it
        memo["predictor_rows"] = {}
        for name in cache.names:
            memo["predictor_rows"].update(columns(name, Prediction(torch.from_numpy(np.asarray(a[f"pred/{name}/positions"])),
                                                                   torch.from_numpy(np.asarray(a[f"pred/{name}/headings"])))))
    table = {k: np.asarray(a[k])[valid] for k in IDENTITY + (("lane_change",) if "lane_change" in a else ())}
    table.update(memo["predictor_rows"])
    with torch.no_grad():
        out = mpf.fuse_episode(_Episodes(steps, mask), predictions, uniforms=uniforms)
        if static_mixture:  # the belief held at b0: depends on the sampler and b0 only
            prior_key = ("static", tuple(fused), mpf.fuser.sampler, tuple(float(v) for v in mpf.fuser.log_prior.detach().reshape(-1)))
            if prior_key not in memo:
                prior = mpf.fuser.initial_log_belief(mask.shape, mask.device)
                counts = mpf.fuser.sample_counts(prior, mpf.num_samples, uniforms=uniforms)
                p = mpf.fuser.combine([predictions[n] for n in fused], counts)[0].reshape(-1)
                memo[prior_key] = columns("static", Prediction(p.positions[flat], p.headings[flat]))
            table.update(memo[prior_key])
        p = out.prediction.reshape(-1)
        table.update(columns("mpf", Prediction(p.positions[flat], p.headings[flat])))
    belief = out.belief.reshape(-1, len(fused))[flat].numpy()[valid]
    counts = out.counts.reshape(-1, len(fused))[flat].numpy()[valid]
    for m, name in enumerate(fused):
        table[f"belief/{name}"] = belief[:, m]
        table[f"count/{name}"] = counts[:, m]
    table["updated"] = out.updated.reshape(-1)[flat].numpy()[valid]
    table["nan_gamma"] = out.nan_gamma.reshape(-1)[flat].numpy()[valid]
    return table
