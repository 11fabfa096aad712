"""One-to-one matching inside a candidate group, with a null-calibrated confidence and named rejections.

Hungarian assignment (``scipy.optimize.linear_sum_assignment``, rectangular allowed) on the
normalised DTW costs. Each assigned pair (r, c) is scored in units of the spread of NON-pair costs:

* ``cost_z = (m0 - c) / s0``: how far below a typical non-pair the pair's cost lies; m0 and s0 are the
  median and the MAD-based standard deviation of the costs of known non-pairs (ego and UMI clips
  of DIFFERENT groups, each centred on its own group), so the score is scale-free whatever the
  encoder.
* ``margin_z = Δ / s_g``: Δ is the assignment's min-marginal, i.e. how much the best one-to-one
  assignment that forbids (r, c) costs more than the chosen one. Unlike the runner-up in the row,
  it credits a pair whose row has a cheaper entry that the assignment rightly gives to another
  clip (on the small synthetic world 9 of 27 true pairs had such a row and were all assigned right).
  A 1 x 1 group has no alternative assignment; its alternative is "no pair", priced at m0.
  s_g is the standard deviation of the group's own costs (:func:`group_spread`; s0 for groups of
  fewer than 3 costs): the clips of one session all look alike, so how much a swap costs is
  measured against how much that group's costs vary, not against the cross-group spread s0.

The two numbers answer two different questions, and a pair must pass BOTH:

* is there a partner at all? ``cost_z`` (a group whose true partner was never recorded);
* is it THIS clip? ``margin_z`` (a group whose takes the descriptor cannot tell apart: two
  clips swapped cost almost the same as the true assignment).

Each is calibrated on the null separately: ego clips of group A are matched against the UMI
clips of group B (A != B) exactly as a real group is, so every such assignment is a pair that
does NOT exist, and ``cost_q = (cost_z - mu_c) / sigma_c``, ``margin_q = (margin_z - mu_m) /
sigma_m`` with (mu, sigma) the mean and standard deviation of that part over the null
assignments. ``score = min(cost_q, margin_q)`` (the weaker evidence) and ``confidence =
Phi(score)``: a pair with confidence q scores, on its weaker count, like the top (1 - q) of
the null assignments.

Why not one summed score (the rule before issue 35): clips of the same session are far closer to
each other than clips of different groups (same task script, scene and operator), so a wrong
clip of the right group gets a ``cost_z`` that no null assignment reaches, and a large
``cost_z`` then bought acceptance for a swap whose ``margin_z`` was at chance level (the demo
world's two false pairs: cost_z 4.9 and 4.2, margin_z 0.15 against a null median of 0.36).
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
MIN_NULL_ASSIGNMENTS = 3  # fewer null assignments cannot give a spread: the parts stay uncalibrated, (0, 1)
MIN_GROUP_COSTS = 3  # a smaller group's margin is in units of s0, not of its own cost spread


@dataclass(frozen=True)
class NullModel:
    """The non-pair reference of the confidence (see the module docstring).

    Attributes:
        cost_median: m0, median normalised DTW cost of known non-pairs.
        cost_spread: s0, MAD-based standard deviation of those costs.
        cost_z_mean, cost_z_std: (mu_c, sigma_c), the null assignments' ``cost_z`` ((0, 1) when too few).
        margin_z_mean, margin_z_std: (mu_m, sigma_m), their ``margin_z`` ((0, 1) when too few).
        n_costs: non-pair costs behind (m0, s0).
        n_assignments: null assignments behind the calibration.
        scores: the null assignments' scores (to report how many a threshold would let through).
    """

    cost_median: float
    cost_spread: float
    cost_z_mean: float = 0.0
    cost_z_std: float = 1.0
    margin_z_mean: float = 0.0
    margin_z_std: float = 1.0
    n_costs: int = 0
    n_assignments: int = 0
    scores: tuple[float, ...] = ()

    @classmethod
    def from_costs(cls, costs: np.ndarray) -> NullModel:
        """(m0, s0) from a flat array of non-pair costs; the calibration left at (0, 1)."""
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
        matches = [m for c in null_groups for m in _assign(c, base)]
        if len(matches) < MIN_NULL_ASSIGNMENTS:
            return base

        def mean_std(values: list[float]) -> tuple[float, float]:
            std = float(np.std(values, ddof=1))
            return float(np.mean(values)), std if std > 0 else 1.0

        calibrated = dataclasses.replace(
            base,
            **dict(zip(("cost_z_mean", "cost_z_std"), mean_std([m.cost_z for m in matches]), strict=True)),
            **dict(zip(("margin_z_mean", "margin_z_std"), mean_std([m.margin_z for m in matches]), strict=True)),
            n_assignments=len(matches),
        )
        return dataclasses.replace(
            calibrated, scores=tuple(calibrated.score(m.cost_z, m.margin_z) for m in matches)
        )

    @property
    def score_mean(self) -> float | None:
        """Mean score of the null assignments (None without any)."""
        return float(np.mean(self.scores)) if self.scores else None

    @property
    def score_std(self) -> float | None:
        """Standard deviation of the null assignments' scores (None with fewer than two)."""
        return float(np.std(self.scores, ddof=1)) if len(self.scores) > 1 else None

    def score(self, cost_z: float, margin_z: float) -> float:
        """``min(cost_q, margin_q)``: the weaker of the two parts, each in null standard deviations."""
        cost_q = (cost_z - self.cost_z_mean) / self.cost_z_std
        margin_q = (margin_z - self.margin_z_mean) / self.margin_z_std
        return min(cost_q, margin_q)

    def accepted_fraction(self, threshold: float) -> float | None:
        """Share of the null assignments whose confidence reaches ``threshold`` (None without any)."""
        if not self.scores:
            return None
        return float(np.mean([self.confidence(s) >= threshold for s in self.scores]))

    @staticmethod
    def confidence(score: float) -> float:
        """Phi(score), in [0, 1]."""
        return 0.5 * (1.0 + math.erf(score / math.sqrt(2.0)))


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


def group_spread(costs: np.ndarray, fallback: float) -> float:
    """The unit of ``margin_z``: the standard deviation of the group's own costs.

    A swap inside a group is priced against how much the costs of THAT group vary (clips of one
    session are all alike, and their differences are small in the units of cross-group costs);
    ``fallback`` (s0) where fewer than 3 costs, or all equal, give no spread.
    """
    if costs.size < MIN_GROUP_COSTS:
        return fallback
    spread = float(np.std(costs, ddof=1))
    return spread if spread > 0 else fallback


def _assign(costs: np.ndarray, null: NullModel) -> list[Match]:
    rows, cols = linear_sum_assignment(costs)
    margins = min_marginals(costs, rows, cols, null.cost_median)
    unit = group_spread(costs, null.cost_spread)
    out = []
    for r, c, margin in zip(rows.tolist(), cols.tolist(), margins.tolist(), strict=True):
        cost_z = (null.cost_median - float(costs[r, c])) / null.cost_spread
        margin_z = margin / unit
        score = null.score(cost_z, margin_z)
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
