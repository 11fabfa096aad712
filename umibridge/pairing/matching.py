"""One-to-one matching inside a candidate group, with a confidence score and named rejections.

Hungarian assignment (``scipy.optimize.linear_sum_assignment``, rectangular allowed) on the
normalised DTW costs. Each assigned pair gets

* a margin score ``1 - c / c_alt``: c_alt is the best competing cost in the pair's row OR column
  (the ego clip's second-best UMI clip, the UMI clip's second-best ego clip); a pair that is no
  better than its runner-up scores 0. Without any competitor c_alt is the null cost below.
* a cost score ``1 - c / c_null``: c_null is the median cost of known non-pairs (clips from
  different groups), so the score is scale-free whatever the encoder.

``confidence = sqrt(margin_score * cost_score)`` (geometric mean: both must be good), in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

REASON_NOT_ASSIGNED = "not_assigned"
REASON_BELOW_CONFIDENCE = "below_confidence"


@dataclass(frozen=True)
class Match:
    """One assigned (row, col) candidate of a group."""

    row: int
    col: int
    cost: float
    alt_cost: float
    margin_score: float
    cost_score: float
    confidence: float
    accepted: bool


def confidence_scores(cost: float, alt_cost: float, null_cost: float | None) -> tuple[float, float, float]:
    """(margin_score, cost_score, confidence) of one assigned pair; see the module docstring."""
    cost_score = 1.0 if null_cost is None or null_cost <= 0 else float(np.clip(1.0 - cost / null_cost, 0.0, 1.0))
    margin_score = 0.0 if alt_cost <= 0 else float(np.clip(1.0 - cost / alt_cost, 0.0, 1.0))
    return margin_score, cost_score, float(np.sqrt(margin_score * cost_score))


def match_group(
    costs: np.ndarray, threshold: float, null_cost: float | None
) -> tuple[list[Match], list[int], list[int]]:
    """Assign rows (ego clips) to columns (UMI clips) one-to-one and score each assignment.

    Args:
        costs: (n_ego, n_umi) finite normalised DTW costs, both sides >= 1.
        threshold: minimum confidence to accept.
        null_cost: median cost of known non-pairs, or None when none could be measured.

    Returns:
        (matches, unassigned_rows, unassigned_cols); each match says whether it was accepted.
    """
    costs = np.asarray(costs, dtype=np.float64)
    rows, cols = linear_sum_assignment(costs)
    matches = []
    for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
        competitors = np.concatenate([np.delete(costs[r], c), np.delete(costs[:, c], r)])
        if len(competitors):
            alt = float(competitors.min())
        else:
            alt = null_cost if null_cost is not None else float("inf")
        margin_score, cost_score, conf = confidence_scores(float(costs[r, c]), alt, null_cost)
        matches.append(Match(r, c, float(costs[r, c]), alt, margin_score, cost_score, conf, conf >= threshold))
    unassigned_rows = sorted(set(range(costs.shape[0])) - set(rows.tolist()))
    unassigned_cols = sorted(set(range(costs.shape[1])) - set(cols.tolist()))
    return matches, unassigned_rows, unassigned_cols
