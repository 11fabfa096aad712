"""One-to-one matching inside a candidate group, with a null-calibrated confidence and named rejections.

Hungarian assignment (``scipy.optimize.linear_sum_assignment``, rectangular allowed) on the
normalised DTW costs. Each assigned pair (r, c) is scored in units of the spread of NON-pair costs:

* ``cost_z = (m0 - c) / s0``: how far below a typical non-pair the pair's cost lies; m0 and s0 are the
  median and the MAD-based standard deviation of the costs of known non-pairs (ego and UMI clips
  of DIFFERENT groups, each centred on its own group), so the score is scale-free whatever the
  encoder.
* ``margin_z = Δ / s0``: Δ is the assignment's min-marginal, i.e. how much the best one-to-one
  assignment that forbids (r, c) costs more than the chosen one. Unlike the runner-up in the row,
  it credits a pair whose row has a cheaper entry that the assignment rightly gives to another
  clip (on the small synthetic world 9 of 27 true pairs had such a row and were all assigned right).
  A 1 x 1 group has no alternative assignment; its alternative is "no pair", priced at m0.
* ``score = cost_z + margin_z``.

The confidence is the score calibrated on the null: ego clips of group A are matched against the
UMI clips of group B (A != B) exactly as a real group is, so every such assignment is a pair that
does NOT exist, and ``confidence = Phi((score - mu0) / sigma0)`` with (mu0, sigma0) the mean and
standard deviation of the scores of those null assignments. A pair with confidence q scores like
the top (1 - q) of assignments in a group whose true partner is missing.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

REASON_NOT_ASSIGNED = "not_assigned"
REASON_BELOW_CONFIDENCE = "below_confidence"
MAD_TO_STD = 1.4826  # MAD x 1.4826 = standard deviation for a normal distribution
MIN_NULL_ASSIGNMENTS = 3  # fewer null assignments cannot give a spread: confidence falls back to Phi(score)


@dataclass(frozen=True)
class NullModel:
    """The non-pair reference of the confidence (see the module docstring).

    Attributes:
        cost_median: m0, median normalised DTW cost of known non-pairs.
        cost_spread: s0, MAD-based standard deviation of those costs.
        score_mean: mu0, mean score of the null assignments (0 when too few).
        score_std: sigma0, their standard deviation (1 when too few).
        n_costs: non-pair costs behind (m0, s0).
        n_assignments: null assignments behind (mu0, sigma0).
        scores: the null assignments' scores (to report how many a threshold would let through).
    """

    cost_median: float
    cost_spread: float
    score_mean: float = 0.0
    score_std: float = 1.0
    n_costs: int = 0
    n_assignments: int = 0
    scores: tuple[float, ...] = ()

    @classmethod
    def from_costs(cls, costs: np.ndarray) -> NullModel:
        """(m0, s0) from a flat array of non-pair costs; the score calibration left at (0, 1)."""
        costs = np.asarray(costs, dtype=np.float64).ravel()
        m0 = float(np.median(costs))
        s0 = MAD_TO_STD * float(np.median(np.abs(costs - m0)))
        if not s0 > 0:  # all costs equal: fall back to the plain spread, then to the scale of the costs
            s0 = float(costs.std()) or max(abs(m0), 1e-12)
        return cls(m0, s0, n_costs=len(costs))

    @classmethod
    def fit(cls, null_groups: list[np.ndarray]) -> NullModel:
        """Fit on the cost matrices of null groups (ego clips of one group x UMI clips of another)."""
        base = cls.from_costs(np.concatenate([np.ravel(c) for c in null_groups]))
        scores = [s for c in null_groups for s in (m.score for m in _assign(c, base))]
        if len(scores) < MIN_NULL_ASSIGNMENTS:
            return base
        std = float(np.std(scores, ddof=1))
        return cls(
            base.cost_median,
            base.cost_spread,
            float(np.mean(scores)),
            std if std > 0 else 1.0,
            base.n_costs,
            len(scores),
            tuple(scores),
        )

    def accepted_fraction(self, threshold: float) -> float | None:
        """Share of the null assignments whose confidence reaches ``threshold`` (None without any)."""
        if not self.scores:
            return None
        return float(np.mean([self.confidence(s) >= threshold for s in self.scores]))

    def confidence(self, score: float) -> float:
        """Phi((score - mu0) / sigma0), in [0, 1]."""
        return 0.5 * (1.0 + math.erf((score - self.score_mean) / (self.score_std * math.sqrt(2.0))))


@dataclass(frozen=True)
class Match:
    """One assigned (row, col) candidate of a group."""

    row: int
    col: int
    cost: float
    margin: float
    cost_z: float
    margin_z: float
    score: float
    confidence: float
    accepted: bool


def min_marginals(costs: np.ndarray, rows: np.ndarray, cols: np.ndarray, alt_cost: float) -> np.ndarray:
    """Extra total cost of the best one-to-one assignment that forbids each chosen (row, col).

    Args:
        costs: (n, m) cost matrix.
        rows: the optimal assignment's rows.
        cols: its columns.
        alt_cost: the price of "no pair" when no other assignment exists (a 1 x 1 group).
    """
    best = float(costs[rows, cols].sum())
    out = np.empty(len(rows))
    for k, (r, c) in enumerate(zip(rows.tolist(), cols.tolist(), strict=True)):
        forbidden = costs.copy()
        forbidden[r, c] = np.inf
        try:
            rr, cc = linear_sum_assignment(forbidden)
            out[k] = float(forbidden[rr, cc].sum()) - best
        except ValueError:  # infeasible: (r, c) is the only possible pair
            out[k] = alt_cost - float(costs[r, c])
    return out


def _assign(costs: np.ndarray, null: NullModel) -> list[Match]:
    rows, cols = linear_sum_assignment(costs)
    margins = min_marginals(costs, rows, cols, null.cost_median)
    out = []
    for r, c, margin in zip(rows.tolist(), cols.tolist(), margins.tolist(), strict=True):
        cost_z = (null.cost_median - float(costs[r, c])) / null.cost_spread
        margin_z = margin / null.cost_spread
        score = cost_z + margin_z
        out.append(Match(r, c, float(costs[r, c]), margin, cost_z, margin_z, score, null.confidence(score), False))
    return out


def match_group(
    costs: np.ndarray, threshold: float, null: NullModel | None
) -> tuple[list[Match], list[int], list[int]]:
    """Assign rows (ego clips) to columns (UMI clips) one-to-one and score each assignment.

    Args:
        costs: (n_ego, n_umi) finite normalised DTW costs, both sides >= 1.
        threshold: minimum confidence to accept.
        null: the non-pair reference; None (nothing could be measured) gives confidence 0 to every match.

    Returns:
        (matches, unassigned_rows, unassigned_cols); each match says whether it was accepted.
    """
    costs = np.asarray(costs, dtype=np.float64)
    if null is None:
        rows, cols = linear_sum_assignment(costs)
        matches = [
            Match(r, c, float(costs[r, c]), 0.0, 0.0, 0.0, 0.0, 0.0, False)
            for r, c in zip(rows.tolist(), cols.tolist(), strict=True)
        ]
    else:
        matches = [dataclasses.replace(m, accepted=m.confidence >= threshold) for m in _assign(costs, null)]
    assigned_rows, assigned_cols = {m.row for m in matches}, {m.col for m in matches}
    unassigned_rows = sorted(set(range(costs.shape[0])) - assigned_rows)
    unassigned_cols = sorted(set(range(costs.shape[1])) - assigned_cols)
    return matches, unassigned_rows, unassigned_cols
