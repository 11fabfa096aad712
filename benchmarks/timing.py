"""The benchmark contract, in one place: every ratio compares two arms timed in the same process.

Each arm is calibrated to at least ``min_seconds`` of work per repeat (a call is repeated until it
has), the two arms alternate for ``repeats`` rounds so that load bursts on a shared machine hit both
alike, and the ratio is the median of the per-round throughput ratios; min / median / max of every
arm are reported beside it. A ratio outside what physics allows fails the bench (:func:`check`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from statistics import median

MIN_SECONDS = 2.0
REPEATS = 5


class ImpossibleRatio(SystemExit):
    """A measured ratio outside its physically possible range: the measurement is broken, not fast."""


def run_calls(fn: Callable[[], float], calls: int) -> tuple[float, float]:
    """(seconds, work) of ``calls`` calls; each call returns the work it did (frames, pairs, 1...)."""
    t0 = time.perf_counter()
    work = 0.0
    for _ in range(calls):
        work += float(fn())
    return time.perf_counter() - t0, work


def calibrate(fn: Callable[[], float], min_seconds: float = MIN_SECONDS) -> int:
    """Calls of ``fn`` that take at least ``min_seconds`` (after one warm-up call)."""
    seconds, _ = run_calls(fn, 1)  # warm-up: imports, allocators, JIT, page cache
    calls = 1
    while True:
        seconds, _ = run_calls(fn, calls)
        if seconds >= min_seconds:
            return calls
        calls = max(calls + 1, int(calls * min_seconds / max(seconds, 1e-9) * 1.1) + 1)


def spread(values: list[float]) -> dict[str, float]:
    return {"min": min(values), "median": median(values), "max": max(values)}


def measure(fn: Callable[[], float], repeats: int = REPEATS, min_seconds: float = MIN_SECONDS) -> dict:
    """One arm alone (where there is nothing to compare it with): seconds and throughput per round."""
    calls = calibrate(fn, min_seconds)
    rounds = [run_calls(fn, calls) for _ in range(repeats)]
    return {"calls_per_round": calls, "seconds": spread([s for s, _ in rounds]),
            "throughput": spread([w / s for s, w in rounds])}


def compare(ours: Callable[[], float], baseline: Callable[[], float], repeats: int = REPEATS,
            min_seconds: float = MIN_SECONDS) -> dict:
    """Interleaved throughput of two arms; ``ratio`` = median over rounds of ours ÷ baseline throughput.

    Args:
        ours: one call of the measured arm; returns the work done (e.g. frames).
        baseline: one call of the reference arm; returns the work done in the same unit.
        repeats: alternating rounds (at least 5 by the contract).
        min_seconds: least wall time of each arm per round.

    Returns:
        ``ratio``, ``ratios`` (per round), and per arm the calls per round, seconds and throughput
        (min / median / max over rounds).
    """
    calls = {"ours": calibrate(ours, min_seconds), "baseline": calibrate(baseline, min_seconds)}
    rounds: dict[str, list[tuple[float, float]]] = {"ours": [], "baseline": []}
    for _ in range(repeats):
        for name, fn in (("baseline", baseline), ("ours", ours)):
            rounds[name].append(run_calls(fn, calls[name]))
    throughput = {k: [w / s for s, w in v] for k, v in rounds.items()}
    ratios = [o / b for o, b in zip(throughput["ours"], throughput["baseline"], strict=True)]
    return {
        "ratio": median(ratios), "ratios": ratios, "repeats": repeats, "min_seconds": min_seconds,
        **{f"{k}_calls_per_round": calls[k] for k in calls},
        **{f"{k}_seconds": spread([s for s, _ in rounds[k]]) for k in rounds},
        **{f"{k}_throughput": spread(throughput[k]) for k in throughput},
    }


def check(ratio: float, low: float | None = None, high: float | None = None, why: str = "") -> float:
    """Return ``ratio``, or fail the bench when it lies outside ``[low, high]`` (``why``: the physics)."""
    if not ratio > 0 or (low is not None and ratio < low) or (high is not None and ratio > high):
        raise ImpossibleRatio(f"impossible ratio {ratio:.4g} (allowed [{low}, {high}]): {why}")
    return ratio
