"""Exact DTW for wide feature sequences: one float64 GEMM for the cost, a compiled DP for the rest.

tslearn computes each local squared distance inside its DP loop (a scalar O(T1*T2*D) loop), so
at DINOv2 widths (D = 384..768) the distance loop is the whole cost. Here the cost matrix is
``|a|^2 + |b|^2 - 2 a b^T`` from ONE float64 GEMM (float32 gave 1 path mismatch in 20,
docs/engineering.md, "DTW numerics"), and only the O(T1*T2) recursion and the backtrack run in
numba. The recursion, the Sakoe-Chiba band and the tie order of the backtrack (diagonal, up,
left; the first minimum wins; row 0 goes left, column 0 goes up) are tslearn's, so the path is
identical to ``tslearn.metrics.dtw_path`` and the distance agrees to ~1e-14 relative.

The length-normalised cost used for matching is ``acc[-1, -1] / len(path)``: the mean squared
distance per step of the warping path (for L2-normalised descriptors it lies in [0, 4]).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit


class DTWInputError(ValueError):
    """A DTW input is empty, not 2-D, non-finite, or the two widths differ."""


@dataclass(frozen=True)
class DTWResult:
    """One alignment.

    Attributes:
        path: (L, 2) int64 array of (i, j) index pairs from (0, 0) to (n-1, m-1).
        distance: sqrt of the accumulated cost (tslearn's ``dtw`` value).
        cost: accumulated squared cost along the path.
        normalized_cost: ``cost / len(path)``, the matching score.
    """

    path: np.ndarray
    distance: float
    cost: float
    normalized_cost: float


def _check_pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if b.ndim == 1:
        b = b[:, None]
    if a.ndim != 2 or b.ndim != 2:
        raise DTWInputError(f"DTW needs (T, D) sequences, got shapes {a.shape} and {b.shape}")
    if len(a) == 0 or len(b) == 0:
        raise DTWInputError(f"DTW needs non-empty sequences, got lengths {len(a)} and {len(b)}")
    if a.shape[1] != b.shape[1]:
        raise DTWInputError(f"feature widths differ: {a.shape[1]} vs {b.shape[1]}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise DTWInputError("DTW inputs contain NaN or Inf")
    return a, b


def _gram(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(a b^T, |a|^2, |b|^2) in float64: the one GEMM of the method."""
    return a @ b.T, np.einsum("ij,ij->i", a, a), np.einsum("ij,ij->i", b, b)


def sqeuclidean_cost(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared Euclidean cost matrix (n, m) by one float64 GEMM, clamped at 0 (rounding can go below)."""
    gram, sq_a, sq_b = _gram(*_check_pair(a, b))
    cost = -2.0 * gram
    cost += sq_a[:, None]
    cost += sq_b[None, :]
    return np.maximum(cost, 0.0, out=cost)


@njit(cache=True, nogil=True)
def band_bounds(n: int, m: int, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Inclusive per-row column bounds of tslearn's Sakoe-Chiba mask (``radius < 0``: no band).

    tslearn widens the band by ``|n - m|`` on the side of the longer series
    (``tslearn/metrics/_masks.py``); per row i the admissible columns are
    ``[i - r - max(0, n - m), i + r + max(0, m - n)]`` clipped to the matrix.
    """
    lo = np.zeros(n, dtype=np.int64)
    hi = np.full(n, m - 1, dtype=np.int64)
    if radius >= 0:
        extra_lo = max(0, n - m)
        extra_hi = max(0, m - n)
        for i in range(n):
            lo[i] = max(0, i - radius - extra_lo)
            hi[i] = min(m - 1, i + radius + extra_hi)
    return lo, hi


@njit(cache=True, nogil=True)
def accumulate(cost: np.ndarray, radius: int) -> np.ndarray:
    """Tslearn's DTW recursion on a precomputed cost; cells outside the band stay +inf.

    The accumulator is padded with an +inf border and a 0 corner, as tslearn's, so the inner
    loop has no branches; the (n, m) result is a view without the border.
    """
    n, m = cost.shape
    lo, hi = band_bounds(n, m, radius)
    acc = np.full((n + 1, m + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(n):
        for j in range(lo[i], hi[i] + 1):
            acc[i + 1, j + 1] = cost[i, j] + min(acc[i, j + 1], acc[i + 1, j], acc[i, j])
    return acc[1:, 1:]


@njit(cache=True, nogil=True)
def accumulate_from_gram(gram: np.ndarray, sq_a: np.ndarray, sq_b: np.ndarray, radius: int) -> np.ndarray:
    """:func:`accumulate` with the cost ``max(|a_i|^2 + |b_j|^2 - 2 a_i.b_j, 0)`` formed on the fly.

    Fusing the cost into the recursion saves four passes over the (n, m) matrix: at T = 900 they
    cost more than the recursion itself (measured on the 2-core dev box).
    """
    n, m = gram.shape
    lo, hi = band_bounds(n, m, radius)
    acc = np.full((n + 1, m + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(n):
        sa = sq_a[i]
        for j in range(lo[i], hi[i] + 1):
            c = max(-2.0 * gram[i, j] + sa + sq_b[j], 0.0)
            acc[i + 1, j + 1] = c + min(acc[i, j + 1], acc[i + 1, j], acc[i, j])
    return acc[1:, 1:]


@njit(cache=True, nogil=True)
def backtrack(acc: np.ndarray) -> np.ndarray:
    """Tslearn's backtrack: from (n-1, m-1), argmin over [diag, up, left], first minimum wins."""
    n, m = acc.shape
    path = np.empty((n + m - 1, 2), dtype=np.int64)
    i, j = n - 1, m - 1
    k = 0
    path[k, 0], path[k, 1] = i, j
    while i > 0 or j > 0:
        if i == 0:
            j -= 1
        elif j == 0:
            i -= 1
        else:
            d, u, left = acc[i - 1, j - 1], acc[i - 1, j], acc[i, j - 1]
            if d <= u and d <= left:
                i -= 1
                j -= 1
            elif u <= left:
                i -= 1
            else:
                j -= 1
        k += 1
        path[k, 0], path[k, 1] = i, j
    return path[: k + 1][::-1].copy()


def dtw_from_cost(cost: np.ndarray, sakoe_chiba_radius: int | None = None) -> DTWResult:
    """DTW on a precomputed (n, m) squared cost matrix.

    Args:
        cost: non-negative float64 cost matrix.
        sakoe_chiba_radius: band radius in steps (tslearn semantics), None for no band.

    Returns:
        The :class:`DTWResult`.
    """
    return _result(accumulate(np.ascontiguousarray(cost, dtype=np.float64), _radius(sakoe_chiba_radius)))


def _radius(sakoe_chiba_radius: int | None) -> int:
    return -1 if sakoe_chiba_radius is None else int(sakoe_chiba_radius)


def _result(acc: np.ndarray) -> DTWResult:
    total = float(acc[-1, -1])
    path = backtrack(acc)
    return DTWResult(path=path, distance=float(np.sqrt(total)), cost=total, normalized_cost=total / len(path))


def dtw(a: np.ndarray, b: np.ndarray, sakoe_chiba_radius: int | None = None) -> DTWResult:
    """DTW between two (T, D) sequences under the squared Euclidean local cost.

    Args:
        a: (n, D) sequence (any float dtype; cast to float64).
        b: (m, D) sequence.
        sakoe_chiba_radius: optional band radius in steps (tslearn semantics).

    Returns:
        The :class:`DTWResult`; ``path`` equals ``tslearn.metrics.dtw_path(a, b)[0]``.

    Raises:
        DTWInputError: on empty, non-finite or width-mismatched inputs.
    """
    gram, sq_a, sq_b = _gram(*_check_pair(a, b))
    return _result(accumulate_from_gram(gram, sq_a, sq_b, _radius(sakoe_chiba_radius)))


def dtw_normalized_costs_torch(
    queries: list[np.ndarray], refs: list[np.ndarray], sakoe_chiba_radius: int | None = None, device: str = "cpu"
) -> np.ndarray:
    """All-pairs normalised DTW costs of a group in one batched torch computation (GPU path).

    Pads every sequence to the longest one, forms the (Q*R, n, m) float64 cost tensor with one
    batched GEMM and runs the recursion as an anti-diagonal wavefront, so each of the n+m-1
    steps updates every pair at once. Padding never leaks: cell (i, j) only depends on cells
    above and to the left. The path length is carried along the recursion with the backtrack's
    tie order (diag, up, left), which picks the same predecessor, so ``cost / length`` equals
    :func:`dtw`'s ``normalized_cost``.

    Args:
        queries: Q sequences (n_q, D).
        refs: R sequences (m_r, D).
        sakoe_chiba_radius: optional band radius in steps (tslearn semantics, per pair).
        device: torch device, e.g. "cuda".

    Returns:
        (Q, R) float64 array of normalised costs.
    """
    import torch  # only for this backend: at the top it added 4 s to `umibridge pair --help` (numba is the default)

    for s in (*queries, *refs):
        _check_pair(s, s)
    nq, nr = len(queries), len(refs)
    n_max, m_max = max(len(q) for q in queries), max(len(r) for r in refs)
    dim = queries[0].shape[1]

    def pad(seqs: list[np.ndarray], length: int) -> torch.Tensor:
        out = np.zeros((len(seqs), length, dim))
        for k, s in enumerate(seqs):
            out[k, : len(s)] = s
        return torch.as_tensor(out, dtype=torch.float64, device=device)

    qa, rb = pad(queries, n_max), pad(refs, m_max)
    qa = qa[:, None].expand(nq, nr, n_max, dim).reshape(nq * nr, n_max, dim)
    rb = rb[None].expand(nq, nr, m_max, dim).reshape(nq * nr, m_max, dim)
    cost = (qa * qa).sum(-1)[:, :, None] + (rb * rb).sum(-1)[:, None, :] - 2.0 * torch.bmm(qa, rb.transpose(1, 2))
    cost = cost.clamp_min(0.0)
    n_len = torch.as_tensor([len(q) for q in queries for _ in refs], device=device)
    m_len = torch.as_tensor([len(r) for _ in queries for r in refs], device=device)
    if sakoe_chiba_radius is not None:
        ii = torch.arange(n_max, device=device)[None, :, None]
        jj = torch.arange(m_max, device=device)[None, None, :]
        r = int(sakoe_chiba_radius)
        lo = ii - r - (n_len - m_len).clamp_min(0)[:, None, None]
        hi = ii + r + (m_len - n_len).clamp_min(0)[:, None, None]
        cost = torch.where((jj >= lo) & (jj <= hi), cost, torch.full_like(cost, torch.inf))

    batch = nq * nr
    # Padded accumulators: row/column 0 are the +inf border, (0, 0) is the 0 start (tslearn's layout).
    acc = torch.full((batch, n_max + 1, m_max + 1), torch.inf, dtype=torch.float64, device=device)
    length = torch.zeros((batch, n_max + 1, m_max + 1), dtype=torch.int64, device=device)
    acc[:, 0, 0] = 0.0
    for k in range(n_max + m_max - 1):
        i = torch.arange(max(0, k - m_max + 1), min(k, n_max - 1) + 1, device=device)
        j = k - i
        diag, up, left = acc[:, i, j], acc[:, i, j + 1], acc[:, i + 1, j]
        take_diag = (diag <= up) & (diag <= left)
        take_up = ~take_diag & (up <= left)
        best = torch.where(take_diag, diag, torch.where(take_up, up, left))
        prev_len = torch.where(
            take_diag, length[:, i, j], torch.where(take_up, length[:, i, j + 1], length[:, i + 1, j])
        )
        acc[:, i + 1, j + 1] = cost[:, i, j] + best
        length[:, i + 1, j + 1] = prev_len + 1
    rows = torch.arange(batch, device=device)
    total = acc[rows, n_len, m_len]
    steps = length[rows, n_len, m_len].to(torch.float64)
    return (total / steps).reshape(nq, nr).cpu().numpy()
