"""The benchmark contract, in one place: every ratio compares two arms timed in the same process.

Each arm is calibrated to at least ``min_seconds`` of work per repeat (a call is repeated until it
has), the two arms alternate for ``repeats`` rounds so that load bursts on a shared machine hit both
alike, and the ratio is the median of the per-round throughput ratios; min / median / max of every
arm are reported beside it. A ratio outside what physics allows fails the bench (:func:`check`).

A round can also alternate the arms within itself (``slices``): each arm's calls of the round are
split into that many slices, run in ABBA order (baseline, ours, ours, baseline, ...), so that load
which changes within a round, not only between rounds, hits both arms alike. bench_features needed it:
with one call (5.7-18 s) per arm per round on a shared 2-core box (load 2 to 7), its per-round
end-to-end / model-only ratios spread from 0.53 to 1.50, and one median came out at an impossible 1.196.

Each round also records the process's CPU seconds. For arms that run on one thread, the ratio of
throughputs per CPU second (``clock="cpu"``) is what the code costs even where other jobs share the
cores: at load 16 on 2 cores, the wall-clock rounds of one comparison (bench_policy_overhead) spread
from 0.39 to 1.18, an impossible ratio among them. On one thread with a core to itself, the wall
time is the CPU time. Both ratios are always reported.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from statistics import median

MIN_SECONDS = 2.0
REPEATS = 5


class ImpossibleRatio(SystemExit):
    """A measured ratio outside its physically possible range: the measurement is broken, not fast."""


class TooLittleWork(SystemExit):
    """A round of an arm ran shorter than the contract's ``min_seconds``: its timing is mostly noise."""


def run_calls(fn: Callable[[], float], calls: int) -> tuple[float, float]:
    """(seconds, work) of ``calls`` calls; each call returns the work it did (frames, pairs, 1...)."""
    t0 = time.perf_counter()
    work = 0.0
    for _ in range(calls):
        work += float(fn())
    return time.perf_counter() - t0, work


def calibrate(fn: Callable[[], float], min_seconds: float = MIN_SECONDS, clock: str = "wall") -> int:
    """Calls of ``fn`` that take at least ``min_seconds`` of ``clock`` (after one warm-up call)."""
    timer = time.process_time if clock == "cpu" else time.perf_counter
    run_calls(fn, 1)  # warm-up: imports, allocators, JIT, page cache
    calls = 1
    while True:
        t0 = timer()
        run_calls(fn, calls)
        seconds = timer() - t0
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
            min_seconds: float = MIN_SECONDS, calls: int | None = None, clock: str = "wall",
            slices: int = 1) -> dict:
    """Interleaved throughput of two arms; ``ratio`` = median over rounds of ours ÷ baseline throughput.

    Args:
        ours: one call of the measured arm; returns the work done (e.g. frames).
        baseline: one call of the reference arm; returns the work done in the same unit.
        repeats: alternating rounds (at least 5 by the contract).
        min_seconds: least time of each arm per round (of ``clock``: wall, or CPU where "cpu").
        calls: calls per round of both arms, for calls of many seconds each: no warm-up and no
            calibration (the caller warms up); a round shorter than ``min_seconds`` then fails
            the bench (:class:`TooLittleWork`). None: calibrated per arm after a warm-up call.
        clock: "wall" (throughput per second) or "cpu" (per CPU second of this process, for arms
            on one thread; see the module docstring) for ``ratio``.
        slices: alternations of the two arms within each round (ABBA order; see the module
            docstring); each arm then makes at least ``slices`` calls per round. 1: each arm's calls
            of a round run in one block.

    Returns:
        ``ratio`` (by ``clock``), ``ratios`` (per round), ``wall_ratio`` / ``cpu_ratio`` and their
        rounds, and per arm the calls per round, seconds, CPU seconds and throughput per wall second
        (min / median / max over rounds).
    """
    if clock not in ("wall", "cpu"):
        raise ValueError(f"clock must be 'wall' or 'cpu', not {clock!r}")
    if slices < 1:
        raise ValueError(f"slices must be >= 1, not {slices}")
    fns = {"baseline": baseline, "ours": ours}
    per_round = {k: max(slices, calls if calls is not None else calibrate(fn, min_seconds, clock))
                 for k, fn in fns.items()}
    rounds: dict[str, list[tuple[float, float]]] = {"ours": [], "baseline": []}
    cpu: dict[str, list[float]] = {"ours": [], "baseline": []}
    for _ in range(repeats):
        totals = {name: [0.0, 0.0, 0.0] for name in fns}  # seconds, work, CPU seconds of this round
        for k in range(slices):
            for name in (fns if k % 2 == 0 else reversed(fns)):  # ABBA: a drift within the round cancels
                share, extra = divmod(per_round[name], slices)
                c0 = time.process_time()
                seconds, work = run_calls(fns[name], share + (k < extra))
                totals[name][2] += time.process_time() - c0
                totals[name][0] += seconds
                totals[name][1] += work
        for name, (seconds, work, cpu_seconds) in totals.items():
            rounds[name].append((seconds, work))
            cpu[name].append(cpu_seconds)
    shortest = min(s for r in rounds.values() for s, _ in r)
    if calls is not None and shortest < min_seconds:  # calibrated arms aim at 1.1x min_seconds already
        raise TooLittleWork(f"a round ran {shortest:.2f} s < {min_seconds} s: give each call more work")
    throughput = {k: [w / s for s, w in v] for k, v in rounds.items()}
    per_cpu = {k: [w / max(c, 1e-9) for (_, w), c in zip(v, cpu[k], strict=True)] for k, v in rounds.items()}
    ratios = {name: [o / b for o, b in zip(x["ours"], x["baseline"], strict=True)]
              for name, x in (("wall", throughput), ("cpu", per_cpu))}
    return {
        "ratio": median(ratios[clock]), "ratios": ratios[clock], "clock": clock,
        "wall_ratio": median(ratios["wall"]), "wall_ratios": ratios["wall"],
        "cpu_ratio": median(ratios["cpu"]), "cpu_ratios": ratios["cpu"],
        "repeats": repeats, "min_seconds": min_seconds, "slices": slices,
        **{f"{k}_calls_per_round": per_round[k] for k in ("ours", "baseline")},
        **{f"{k}_seconds": spread([s for s, _ in rounds[k]]) for k in rounds},
        **{f"{k}_cpu_seconds": spread(cpu[k]) for k in cpu},
        **{f"{k}_throughput": spread(throughput[k]) for k in throughput},
    }


def median_standard_error(values: list[float]) -> float:
    """Standard error of the median of ``values``, from their spread (robust: 1.4826 x the median absolute
    deviation stands for the standard deviation, so one burst-hit round does not inflate it)."""
    if len(values) < 2:
        return float("inf")
    mid = median(values)
    sigma = 1.4826 * median(abs(v - mid) for v in values)
    return 1.2533 * sigma / len(values) ** 0.5  # sqrt(pi / 2): the median's efficiency for normal noise


def check(ratio: float, low: float | None = None, high: float | None = None, why: str = "") -> float:
    """Return ``ratio``, or fail the bench when it lies outside ``[low, high]`` (``why``: the physics)."""
    if not ratio > 0 or (low is not None and ratio < low) or (high is not None and ratio > high):
        raise ImpossibleRatio(f"impossible ratio {ratio:.4g} (allowed [{low}, {high}]): {why}")
    return ratio
