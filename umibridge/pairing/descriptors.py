"""Sequence descriptors for DTW pairing, built from the cached DINOv2 features.

Per episode: CLS tokens, the mean over the patch grid (``pooled``) or the patch grid average-pooled
to a coarse ``grid_side x grid_side`` layout and flattened (``grid``, the default), L2-normalised
per frame (so the squared distance is ``2 - 2 cos`` and lies in [0, 4] whatever the encoder's
scale), optionally projected by a PCA fitted on a sample of frames, then linearly resampled onto
a common time grid so that ego (30 fps) and UMI (59.94 Hz raw) clips are compared step for step.
The stage then removes the mean of each group's side (``PairConfig.center``) so that the static
look of bare hands vs the gripper and of the scene does not swamp what differs between takes,
and, for the warping path only, appends the time derivative (:func:`with_motion`).

Why a coarse grid: a random-weight ViT keeps WHERE things are in its patch tokens far better than
in CLS (the tiny encoder's CLS tokens have cosine >= 0.998 to their episode mean); docs/pairing.md,
"Descriptors", has the measurements behind the default.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


class PairingInputError(ValueError):
    """Base class of the named input errors of the pairing stage."""


class MissingFeaturesError(PairingInputError):
    """The feature store has no features for an (dataset, camera, episode)."""


class NaNFeaturesError(PairingInputError):
    """An episode's features contain NaN or Inf."""


class FeatureShapeError(PairingInputError):
    """Features and frame indices disagree in length, or the features have the wrong rank."""


class RateMismatchError(PairingInputError):
    """Feature rates are inconsistent (store fps vs frame indices) or differ with resampling off."""


@runtime_checkable
class FeatureStore(Protocol):
    """What pairing needs from the feature cache (implemented by ``umibridge.features.FeatureStore``)."""

    def get(self, dataset: str, camera: str, episode_index: int, kind: str = "cls") -> np.ndarray:
        """(T, D) CLS features, or (T, h, w, D) patches for ``kind="pooled"``."""
        ...

    def frame_indices(self, dataset: str, camera: str, episode_index: int) -> np.ndarray:
        """The LeRobot ``frame_index`` of each kept feature row, shape (T,)."""
        ...

    def fps(self, dataset: str, camera: str) -> float:
        """Feature rows per second after the temporal stride."""
        ...


@dataclass(frozen=True)
class Sequence:
    """One episode's descriptor on the common time grid.

    Attributes:
        values: (N, D) float64 descriptors, one row per grid step.
        times: (N,) seconds from the episode start of each grid step.
        frame_indices: LeRobot frame indices of the cached feature rows (for snapping samples).
        episode_fps: the dataset fps (LeRobot timestamp = frame_index / fps).
    """

    values: np.ndarray
    times: np.ndarray
    frame_indices: np.ndarray
    episode_fps: float

    def frame_at(self, t: np.ndarray | float) -> np.ndarray:
        """Nearest CACHED LeRobot frame index to time ``t`` (seconds), so samples always have features."""
        kept = self.frame_indices / self.episode_fps
        t = np.asarray(t, dtype=np.float64)
        right = np.clip(np.searchsorted(kept, t), 0, len(kept) - 1)
        left = np.clip(right - 1, 0, len(kept) - 1)
        pick = np.where(np.abs(t - kept[left]) <= np.abs(kept[right] - t), left, right)
        return self.frame_indices[pick]

    def centred(self, mean: np.ndarray, scale: np.ndarray | None = None) -> Sequence:
        """The sequence with ``mean`` removed from every step (then divided by ``scale`` per dimension), normalised."""
        values = self.values - mean
        if scale is not None:
            values = values / scale
        return dataclasses.replace(self, values=np.ascontiguousarray(l2_normalize(values)))


def l2_normalize(x: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Row-wise L2 normalisation (rows of zeros stay zero)."""
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), eps)


def grid_pool(patches: np.ndarray, side: int, chunk: int = 256) -> np.ndarray:
    """(T, n, n, D) patch grid -> (T, side * side * D): average over ``side x side`` cells, flattened.

    Cells are the adaptive-pooling bins ``[floor(i n / side), ceil((i + 1) n / side))`` so any n works;
    ``side`` is capped at n. Rows go through in chunks in float32, so a (900, 16, 16, 768) episode
    never needs its float64 copy (1.4 GB).
    """
    n = patches.shape[1]
    side = min(side, n)
    edges = [(i * n // side, -(-(i + 1) * n // side)) for i in range(side)]
    out = np.empty((len(patches), side, side, patches.shape[-1]), dtype=np.float64)
    for start in range(0, len(patches), chunk):
        block = np.asarray(patches[start : start + chunk], dtype=np.float32)
        for i, (r0, r1) in enumerate(edges):
            for j, (c0, c1) in enumerate(edges):
                out[start : start + chunk, i, j] = block[:, r0:r1, c0:c1].mean(axis=(1, 2))
    return out.reshape(len(patches), -1)


def load_frame_features(
    store: FeatureStore, dataset: str, camera: str, episode_index: int, kind: str, grid_side: int = 4
) -> np.ndarray:
    """(T, D') float64 per-frame vectors: CLS, the patch mean (``pooled``) or the flattened coarse ``grid``.

    Raises:
        MissingFeaturesError: the store has nothing for this episode.
        FeatureShapeError: wrong rank for ``kind``.
        NaNFeaturesError: non-finite values.
    """
    store_kind = "cls" if kind == "cls" else "pooled"
    try:
        feats = store.get(dataset, camera, episode_index, kind=store_kind)
    except (KeyError, FileNotFoundError, LookupError) as e:
        raise MissingFeaturesError(f"no {kind} features for {dataset}/{camera} episode {episode_index}: {e}") from e
    if feats is None or len(feats) == 0:
        raise MissingFeaturesError(f"empty {kind} features for {dataset}/{camera} episode {episode_index}")
    if store_kind == "pooled":
        if feats.ndim != 4:
            raise FeatureShapeError(f"patch features must be (T, h, w, D), got {feats.shape}")
        feats = grid_pool(feats, 1 if kind == "pooled" else grid_side)
    elif feats.ndim != 2:
        raise FeatureShapeError(f"cls features must be (T, D), got {feats.shape}")
    feats = np.asarray(feats, dtype=np.float64)
    if not np.isfinite(feats).all():
        raise NaNFeaturesError(f"{dataset}/{camera} episode {episode_index}: features contain NaN/Inf")
    return feats


def with_motion(seq: Sequence, motion_s: float) -> Sequence:
    """Append ``motion_s x d(values)/dt`` (central differences on the grid), then re-normalise.

    The change over ``motion_s`` seconds sits beside the look: without it, the path wanders
    through the stretches where the picture barely changes (any step there costs the same).
    """
    if motion_s <= 0 or len(seq.values) < 2:
        return seq
    rate = 1.0 / float(np.median(np.diff(seq.times)))
    motion = np.gradient(seq.values, axis=0) * (rate * motion_s)
    return dataclasses.replace(seq, values=np.ascontiguousarray(l2_normalize(np.hstack([seq.values, motion]))))


def resample(values: np.ndarray, times: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of (T, D) ``values`` at ``times`` onto a grid of step ``1 / rate_hz``."""
    grid = np.arange(0.0, times[-1] - times[0] + 1e-9, 1.0 / rate_hz) + times[0]
    idx = np.clip(np.searchsorted(times, grid, side="right") - 1, 0, len(times) - 1)
    nxt = np.minimum(idx + 1, len(times) - 1)
    span = np.where(nxt > idx, times[nxt] - times[idx], 1.0)
    w = np.clip((grid - times[idx]) / span, 0.0, 1.0)[:, None]
    return (1.0 - w) * values[idx] + w * values[nxt], grid


@dataclass
class PCAProjection:
    """A PCA fitted on a frame sample (mean and top components), applied to every sequence."""

    mean: np.ndarray
    components: np.ndarray  # (k, D)

    @classmethod
    def fit(cls, sample: np.ndarray, n_components: int) -> PCAProjection:
        """Fit on an (N, D) sample by SVD; ``n_components`` is capped by the sample's rank."""
        mean = sample.mean(axis=0)
        _, _, vt = np.linalg.svd(sample - mean, full_matrices=False)
        return cls(mean=mean, components=vt[: min(n_components, len(vt))])

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Project (N, D) rows onto the components."""
        return (x - self.mean) @ self.components.T


def build_sequence(
    feats: np.ndarray,
    frame_indices: np.ndarray,
    episode_fps: float,
    store_fps: float,
    rate_hz: float | None,
    projection: PCAProjection | None = None,
    rate_tolerance: float = 0.05,
) -> Sequence:
    """Descriptor of one episode: L2-normalise, project, resample, re-normalise.

    Args:
        feats: (T, D) per-frame vectors from :func:`load_frame_features`.
        frame_indices: (T,) LeRobot frame indices of those rows (strictly increasing).
        episode_fps: the dataset fps (frame_index / fps = seconds).
        store_fps: the store's declared feature rate; checked against the frame-index spacing.
        rate_hz: common grid rate; None keeps the store's rows as they are.
        projection: optional PCA.
        rate_tolerance: relative tolerance of the rate check.

    Raises:
        FeatureShapeError: rows and frame indices differ in number, or indices are not increasing.
        RateMismatchError: the frame-index spacing does not match ``store_fps``.
    """
    frame_indices = np.asarray(frame_indices, dtype=np.int64)
    if len(frame_indices) != len(feats):
        raise FeatureShapeError(f"{len(feats)} feature rows but {len(frame_indices)} frame indices")
    if len(frame_indices) > 1 and np.any(np.diff(frame_indices) <= 0):
        raise FeatureShapeError("feature frame indices are not strictly increasing")
    if len(frame_indices) > 1:
        implied = episode_fps / float(np.median(np.diff(frame_indices)))
        if abs(implied - store_fps) > rate_tolerance * store_fps:
            raise RateMismatchError(
                f"store says {store_fps:.4g} feature rows/s but frame indices imply {implied:.4g} "
                f"(dataset fps {episode_fps:.4g})"
            )
    x = l2_normalize(feats)
    if projection is not None:
        x = l2_normalize(projection(x))
    times = frame_indices / float(episode_fps)
    if rate_hz is not None and len(x) > 1:
        x, times = resample(x, times, rate_hz)
        x = l2_normalize(x)
    return Sequence(
        values=np.ascontiguousarray(x), times=times, frame_indices=frame_indices, episode_fps=float(episode_fps)
    )
