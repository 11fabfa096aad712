"""Stage 1 evaluation metrics (the paper's Table II), as pure functions of arrays.

Nothing here knows about the model: the evaluator (:mod:`umibridge.lam.evaluate`) encodes held-out
samples and hands latents, decoded actions and predicted residuals to these functions. Each metric
is defined in ``docs/method.md`` ("Stage 1 evaluation"); the choices the paper leaves open are:

* **Action normalization.** Every action dimension is centred on the *training split's* mean and
  divided by its group's pooled training standard deviation (dp, r6d, g; per chunk step) before the
  error is taken (:class:`ErrorNormalizer`), so predicting the training mean scores 1.0
  (:func:`mean_action_rmse` is that baseline). The same statistics are used for every variant.
* **Pose RMSE** is over the 9 pose dimensions of one arm (Δp and r6d, all steps of the chunk);
  **gripper error** is the RMSE of the gripper dimension alone.
* **FDM score** is the mean cosine between the predicted and the true patch-feature residual
  (higher is better; 1.0 is a perfect forward model, 0.0 an uninformed one).
* **Retrieval** ranks a gallery by cosine similarity; a query's hit is any gallery item of the same
  episode within ``tolerance`` frames of the query's own instant (neighbouring frames are
  near-duplicates, so exact-frame retrieval measures noise). :func:`chance_recall_at_k` is the exact
  chance level of that rule.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import comb

import numpy as np
from scipy.stats import binomtest

POSE_DIMS = 9  # Δp (3) + r6d (6) of one arm, one step
ARM_DIMS = 10  # + the absolute gripper opening


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (the paper's EH R@5 interval), SciPy's.

    Args:
        successes: number of hits.
        n: number of trials (the retrieval pool size).
        confidence: two-sided confidence level.

    Returns:
        ``(low, high)``; ``(0.0, 1.0)`` when ``n == 0``.
    """
    if n == 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes must lie in [0, n={n}], got {successes}")
    interval = binomtest(successes, n).proportion_ci(confidence_level=confidence, method="wilson")
    return float(interval.low), float(interval.high)


ARM_GROUPS = (slice(0, 3), slice(3, POSE_DIMS), slice(POSE_DIMS, ARM_DIMS))  # dp, r6d, g of one step
# Smallest spread each group is divided by: 1 mm for dp and g, 0.01 for r6d entries (~0.6 degrees). An arm
# that barely rotates in the training split would otherwise turn a 5-degree error into thousands of units.
ARM_GROUP_FLOORS = (1e-3, 1e-2, 1e-3)


@dataclass(frozen=True)
class ErrorNormalizer:
    """Z-scoring of action chunks for the evaluation's errors, fit on the training split only.

    Not the model's own ``umibridge.lam.model.ActionNormalizer`` (its training targets): every variant is
    scored with these same statistics, whatever its model learned.

    Each dimension is centred on its own training mean and divided by the pooled standard deviation of
    its group (dp, r6d or g) at the same chunk step: the root of the group's mean per-dimension variance.
    Per-dimension scaling would divide the near-constant r6d entries of small relative rotations by a
    near-zero spread and let them dominate; pooled, predicting the training mean scores exactly 1.0 in
    every group.

    Attributes:
        mean: ``(D,)`` training mean of each flattened action dimension.
        std: ``(D,)`` the pooled group standard deviation each dimension is divided by.
    """

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, actions: np.ndarray, groups: tuple[slice, ...] | None = ARM_GROUPS,
            floors: tuple[float, ...] = ARM_GROUP_FLOORS) -> ErrorNormalizer:
        """Fit on ``(N, ..., C)`` training actions.

        Args:
            actions: training actions; the last axis is split by ``groups``.
            groups: slices of the last axis pooled together (None: every dimension on its own).
            floors: the smallest standard deviation of each group (the first one when ``groups`` is None).
        """
        a = actions.astype(np.float64)
        var = a.var(0)
        if groups is None:
            std = np.maximum(np.sqrt(var), floors[0])
        else:
            std = np.empty_like(var)
            for g, floor in zip(groups, floors, strict=True):
                std[..., g] = np.maximum(np.sqrt(var[..., g].mean(-1, keepdims=True)), floor)
        return cls(mean=a.mean(0).ravel(), std=std.ravel())

    def __call__(self, actions: np.ndarray) -> np.ndarray:
        """Normalize ``(N, ...)`` actions; returns the same shape."""
        flat = actions.reshape(len(actions), -1)
        return ((flat - self.mean) / self.std).reshape(actions.shape)


def arm_errors(pred: np.ndarray, true: np.ndarray, active: np.ndarray | None = None) -> dict[str, float]:
    """Pose RMSE (and its translation and rotation parts) and gripper RMSE of one arm's normalized chunks.

    The parts are reported because the pose RMSE pools 3 Δp with 6 r6d entries: where a world's grippers
    barely rotate, the r6d entries are near noise (every model and baseline scores ≈ 1 on them) and hide
    what the translation part shows.

    Args:
        pred: ``(N, H, 10)`` normalized predicted chunks of one arm.
        true: ``(N, H, 10)`` normalized true chunks.
        active: ``(N,)`` bool, the samples where the arm is active (idle arms are excluded).

    Returns:
        ``{"pose_rmse", "translation_rmse", "rotation_rmse", "gripper_rmse", "n"}`` (NaN errors when no
        sample is active).
    """
    if pred.shape != true.shape or pred.shape[-1] != ARM_DIMS:
        raise ValueError(f"expected matching (N, H, {ARM_DIMS}) arrays, got {pred.shape} and {true.shape}")
    keep = np.ones(len(pred), bool) if active is None else np.asarray(active, bool)
    if not keep.any():
        nan = float("nan")
        return {"pose_rmse": nan, "translation_rmse": nan, "rotation_rmse": nan, "gripper_rmse": nan, "n": 0}
    err = (pred[keep] - true[keep]).astype(np.float64)
    dp, r6d, _ = ARM_GROUPS
    return {
        "pose_rmse": float(np.sqrt(np.mean(err[..., :POSE_DIMS] ** 2))),
        "translation_rmse": float(np.sqrt(np.mean(err[..., dp] ** 2))),
        "rotation_rmse": float(np.sqrt(np.mean(err[..., r6d] ** 2))),
        "gripper_rmse": float(np.sqrt(np.mean(err[..., POSE_DIMS] ** 2))),
        "n": int(keep.sum()),
    }


def spread_over_seeds(values) -> dict[str, float]:
    """``{"mean", "std", "n"}`` of one figure over a study's seeds (non-finite values left out; std with
    ddof 1, 0 for a single seed): the cell of the Stage 1 and Stage 2 study tables.
    """
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return {"mean": float(v.mean()) if len(v) else float("nan"), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
            "n": int(len(v))}


def mean_action_rmse(true: np.ndarray, active: np.ndarray | None = None) -> dict[str, float]:
    """The mean-action baseline: :func:`arm_errors` of predicting the training mean (0 once normalized)."""
    return arm_errors(np.zeros_like(true), true, active)


def fdm_score(pred_residual: np.ndarray, true_residual: np.ndarray, eps: float = 1e-8) -> float:
    """Mean cosine between predicted and true patch-feature residuals (flattened per sample); higher is better."""
    a = pred_residual.reshape(len(pred_residual), -1).astype(np.float64)
    b = true_residual.reshape(len(true_residual), -1).astype(np.float64)
    cos = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + eps)
    return float(cos.mean())


def _unit(x: np.ndarray) -> np.ndarray:
    x = x.astype(np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-8)


def hit_ranks(
    queries: np.ndarray,
    gallery: np.ndarray,
    query_episode: np.ndarray,
    query_time: np.ndarray,
    gallery_episode: np.ndarray,
    gallery_time: np.ndarray,
    tolerance: int = 0,
    chunk: int = 1024,
) -> np.ndarray:
    """1-based rank of each query's best-ranked hit in a cosine-similarity ranking of the gallery.

    A hit is a gallery item of the query's episode within ``tolerance`` time steps of the query.
    Memory is ``chunk × len(gallery)`` floats, so every-frame galleries of any size fit.

    Returns:
        ``(Q,)`` int ranks; ``len(gallery) + 1`` for a query with no hit in the gallery.
    """
    q, g = _unit(queries), _unit(gallery)
    ranks = np.empty(len(q), dtype=np.int64)
    for s in range(0, len(q), chunk):
        sim = q[s : s + chunk] @ g.T
        hit = (query_episode[s : s + chunk, None] == gallery_episode[None]) & (
            np.abs(query_time[s : s + chunk, None] - gallery_time[None]) <= tolerance
        )
        best_hit = np.where(hit, sim, -np.inf).max(1)
        # Rank = 1 + gallery items strictly more similar than the best hit (ties favour the hit).
        ranks[s : s + chunk] = 1 + (sim > best_hit[:, None]).sum(1)
        ranks[s : s + chunk][~hit.any(1)] = len(g) + 1
    return ranks


def recall_curve(ranks: np.ndarray, ks: range | list[int] = range(1, 21)) -> dict[int, float]:
    """R@k for each k: the share of queries whose best hit ranks within the top k."""
    return {int(k): float(np.mean(ranks <= k)) for k in ks}


def chance_recall_at_k(n_gallery: int, n_hits: np.ndarray, k: int) -> float:
    """Expected R@k of a random ranking: mean over queries of 1 − C(N − m, k) / C(N, k), m hits each."""
    if k >= n_gallery:
        return 1.0  # every item is in the top k
    total = comb(n_gallery, k)
    return float(np.mean([1.0 - comb(n_gallery - int(m), k) / total for m in n_hits]))


def fit_linear_probe(x_train: np.ndarray, y_train: np.ndarray, ridge: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Ridge regression ``y ≈ x @ W + b`` on training rows only (the paper's † linear action probe).

    The ridge penalty is scaled by the mean feature variance so one value fits latents of any scale.

    Returns:
        ``(W, b)`` with ``W`` of shape ``(D_in, D_out)``.
    """
    x = x_train.reshape(len(x_train), -1).astype(np.float64)
    y = y_train.reshape(len(y_train), -1).astype(np.float64)
    mx, my = x.mean(0), y.mean(0)
    xc = x - mx
    w = _ridge_weights(xc, _ridge_system(xc, y - my), ridge)
    return w, my - mx @ w


def _ridge_system(xc: np.ndarray, yc: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """``(Gram, right-hand side, penalty scale, dual)`` of a centred ridge problem, solved by :func:`_ridge_weights`.

    Wider than tall (raw feature grids), the dual form ``Xᵀ (X Xᵀ + λI)⁻¹ Y`` is the same solution with an
    N x N system instead of D_in x D_in; trace(X Xᵀ) = trace(Xᵀ X), so the penalty scale (the mean input
    variance) is the same in either form.
    """
    dual = xc.shape[1] > len(xc)
    gram = xc @ xc.T if dual else xc.T @ xc
    scale = max(float(np.trace(gram)) / max(xc.shape[1], 1), 1e-12)
    return gram, (yc if dual else xc.T @ yc), scale, dual


def _ridge_weights(xc: np.ndarray, system: tuple[np.ndarray, np.ndarray, float, bool], ridge: float) -> np.ndarray:
    gram, rhs, scale, dual = system
    coef = np.linalg.solve(gram + ridge * scale * np.eye(len(gram)), rhs)
    return xc.T @ coef if dual else coef


def select_ridge(x_train: np.ndarray, y_train: np.ndarray, groups: np.ndarray, ridges: tuple[float, ...],
                 folds: int = 4) -> float:
    """The ridge of ``ridges`` with the lowest grouped cross-validated squared error on the training rows.

    Rows of one group (an episode) are never split between a fold's fit and its test, so the choice is
    made on unseen episodes, as the held-out split will score it, without looking at the held-out split.
    Each fold builds its Gram matrix once and solves it for every ridge: the same solutions as
    :func:`fit_linear_probe` (a solve per ridge took 0.26 s at 1,024 inputs, an eigendecomposition 8.8 s).

    Args:
        x_train: ``(N, ...)`` probe inputs.
        y_train: ``(N, ...)`` targets.
        groups: ``(N,)`` group of each row; fewer than 2 groups returns ``ridges[0]``.
        ridges: candidate penalties (relative, as :func:`fit_linear_probe`).
        folds: number of folds (at most the number of groups).
    """
    unique = np.unique(groups)
    if len(unique) < 2:
        return ridges[0]
    fold_of = {g: i % min(folds, len(unique)) for i, g in enumerate(unique)}
    fold = np.array([fold_of[g] for g in groups])
    x = x_train.reshape(len(x_train), -1).astype(np.float64)
    y = y_train.reshape(len(y_train), -1).astype(np.float64)
    errors = np.zeros(len(ridges))
    for k in np.unique(fold):
        fit, test = fold != k, fold == k
        mx, my = x[fit].mean(0), y[fit].mean(0)
        xc = x[fit] - mx
        system = _ridge_system(xc, y[fit] - my)
        for i, ridge in enumerate(ridges):
            pred = (x[test] - mx) @ _ridge_weights(xc, system, ridge) + my
            errors[i] += float(((pred - y[test]) ** 2).sum())
    return ridges[int(np.argmin(errors))]


def apply_linear_probe(probe: tuple[np.ndarray, np.ndarray], x: np.ndarray) -> np.ndarray:
    """Predict with a probe from :func:`fit_linear_probe`; returns ``(N, D_out)``."""
    w, b = probe
    return x.reshape(len(x), -1).astype(np.float64) @ w + b


def task_phase_features(task: np.ndarray, phase: np.ndarray, n_tasks: int, bins: int = 10) -> np.ndarray:
    """One-hot of (task, normalized-episode-time bin): the scripted-world baseline's only inputs.

    A ridge probe on these predicts the mean action of each task phase; a variant that does not beat it
    has learned the script, not the motion.
    """
    b = np.clip((np.asarray(phase) * bins).astype(np.int64), 0, bins - 1)
    out = np.zeros((len(b), n_tasks * bins), dtype=np.float32)
    out[np.arange(len(b)), np.asarray(task, np.int64) * bins + b] = 1.0
    return out


# ----------------------------------------------------------------------------- tests over a study's seeds
def one_sided_t_p(values, null: float = 0.0, greater: bool = True) -> float:
    """One-sided p of a one-sample t-test of the mean of ``values`` against ``null`` (H1: mean > null when
    ``greater``, else mean < null), df = n − 1; the test on a study's per-seed paired differences.

    Returns NaN for fewer than 2 finite values. With zero spread the p is 0 when the mean lies on H1's side
    of ``null`` and 1 otherwise (every seed agrees exactly).
    """
    from scipy.stats import t as student_t

    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if len(x) < 2:
        return float("nan")
    diff = float(x.mean()) - null
    if not greater:
        diff = -diff
    sd = float(x.std(ddof=1))
    if sd == 0.0:
        return 0.0 if diff > 0 else 1.0
    return float(student_t.sf(diff / (sd / np.sqrt(len(x))), len(x) - 1))


def sign_flip_p(values, null: float = 0.0, greater: bool = True, max_exact: int = 16) -> float:
    """Exact one-sided p of the paired sign-flip permutation test of ``mean(values) > null`` (or ``< null``).

    Under H0 each centred value ``x − null`` is as likely positive as negative: the p is the share of the
    ``2^n`` sign patterns whose mean is at least the observed one. It assumes no distribution, but its
    smallest p is ``2^-n`` (1/32 at 5 seeds). NaN for fewer than 2 values.

    Raises:
        ValueError: more than ``max_exact`` values (2^n patterns).
    """
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)] - null
    if not greater:
        x = -x
    n = len(x)
    if n < 2:
        return float("nan")
    if n > max_exact:
        raise ValueError(f"sign_flip_p enumerates 2^n patterns; n = {n} > {max_exact}")
    signs = 1 - 2 * ((np.arange(2**n)[:, None] >> np.arange(n)) & 1)  # (2^n, n) of ±1
    means = (signs * x).mean(1)
    return float(np.mean(means >= x.mean() - 1e-12))


def mean_interval(values, confidence: float = 0.90) -> tuple[float, float]:
    """Two-sided Student-t confidence interval of the mean of ``values`` (NaN below 2 finite values).

    At ``confidence = 1 − 2α`` its bounds are the one-sided tests at level α: a bound beyond a threshold
    is that test's rejection (TOST's equivalence is this interval lying inside ``±margin``).
    """
    from scipy.stats import t as student_t

    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if len(x) < 2:
        return float("nan"), float("nan")
    half = float(student_t.ppf(0.5 + confidence / 2, len(x) - 1)) * float(x.std(ddof=1)) / np.sqrt(len(x))
    return float(x.mean()) - half, float(x.mean()) + half
