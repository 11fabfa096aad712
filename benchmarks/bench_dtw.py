"""DTW speed: our GEMM-cost + numba DP vs tslearn.metrics.dtw, and pairing wall time as groups grow.

ratio = tslearn time / ours (best of interleaved repeats, full DTW incl. the cost matrix and the backtrack),
the SMALLEST over D in {384, 768} x T in {300, 900}, BLAS pinned to one thread (threadpoolctl), with
the warping path checked identical to tslearn.metrics.dtw_path in every case. Writes
outputs/bench/dtw.json and outputs/bench/dtw_pairing_scaling.png.
"""

import json
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits
from tslearn.metrics import dtw as tslearn_dtw
from tslearn.metrics import dtw_path as tslearn_dtw_path

from umibridge.pairing import run_pairing
from umibridge.pairing.dtw import dtw
from umibridge.pairing.sim import make_sim_world

OUT = Path("outputs/bench")
REPEATS = {300: (7, 21), 900: (3, 9)}  # (tslearn, ours): fewer at T=900 keeps the run under ~3 min


def _interleaved_best(fn_a, fn_b, repeats_a, repeats_b):
    """Best-of-N wall times of two functions, measured alternately so that load bursts on the shared
    2-core box hit both arms alike; best-of (not the median) is the least contention-sensitive."""
    times_a, times_b = [], []
    for k in range(max(repeats_a, repeats_b)):
        for fn, times, n in ((fn_a, times_a, repeats_a), (fn_b, times_b, repeats_b)):
            if k < n:
                t0 = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t0)
    return min(times_a), min(times_b), float(np.median(times_a)), float(np.median(times_b))


def _sequences(rng, t, d):
    """DINOv2-like: a shared random walk seen at two different speeds, plus noise (float32 as cached)."""
    base = np.cumsum(rng.normal(size=(2 * t, d)), axis=0)
    a = base[np.sort(rng.choice(2 * t, t, replace=False))] + rng.normal(size=(t, d))
    b = base[np.sort(rng.choice(2 * t, t, replace=False))] + rng.normal(size=(t, d))
    return a.astype(np.float32), b.astype(np.float32)


def bench_dtw(rng):
    small = _sequences(rng, 20, 8)
    tslearn_dtw(*small), tslearn_dtw_path(*small), dtw(*small)  # compile both before timing
    cases = []
    for d in (384, 768):
        for t in (300, 900):
            a, b = _sequences(rng, t, d)
            path, dist = tslearn_dtw_path(a, b)
            ours = dtw(a, b)
            identical = [tuple(p) for p in ours.path.tolist()] == path
            rel_err = abs(ours.distance - dist) / dist
            n_ts, n_ours = REPEATS[t]
            t_ts, t_ours, med_ts, med_ours = _interleaved_best(
                lambda a=a, b=b: tslearn_dtw(a, b), lambda a=a, b=b: dtw(a, b), n_ts, n_ours
            )
            cases.append(
                {
                    "D": d,
                    "T": t,
                    "tslearn_s": t_ts,
                    "ours_s": t_ours,
                    "ratio": t_ts / t_ours,
                    "tslearn_median_s": med_ts,
                    "ours_median_s": med_ours,
                    "identical_path": identical,
                    "distance_rel_err": rel_err,
                }
            )
            print(
                f"  D={d} T={t}: tslearn {t_ts * 1e3:.1f} ms, ours {t_ours * 1e3:.2f} ms, "
                f"x{t_ts / t_ours:.1f}, identical path {identical}"
            )
    return cases


def bench_pairing_scaling():
    """Wall time of run_pairing as groups grow (all-pairs DTW inside a group is quadratic in its size)."""
    rows = []
    for takes in (1, 2, 4, 8, 16, 32):  # the first run (1x1) warms imports and plotting up; not reported
        with tempfile.TemporaryDirectory() as tmp:
            world = make_sim_world(
                tmp, n_groups=2, takes_per_group=takes, extra_ego_per_group=0, ego_only_groups=0, dim=384, seed=takes
            )
            t0 = time.perf_counter()
            summary = run_pairing(world.datasets_dir, None, Path(tmp) / "out", store=world.store)
            wall = time.perf_counter() - t0
        if takes == 1:
            continue
        rows.append(
            {
                "group_size_per_side": takes,
                "n_groups": 2,
                "dtw_alignments": 2 * takes * takes,
                "wall_s": wall,
                "n_pairs": summary["n_pairs"],
            }
        )
        print(f"  group {takes}x{takes} (2 groups): {wall:.2f} s, {summary['n_pairs']} pairs")
    return rows


def plot_scaling(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    k = [r["group_size_per_side"] for r in rows]
    ax.plot(k, [r["wall_s"] for r in rows], "o-", label="run_pairing wall time")
    scale = rows[-1]["wall_s"] / rows[-1]["dtw_alignments"]
    ax.plot(k, [scale * r["dtw_alignments"] for r in rows], "--", color="grey", label="quadratic in k (k*k DTWs)")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("clips per side of each group (k; k*k DTWs per group)")
    ax.set_ylabel("seconds")
    ax.set_title("pairing wall time as groups grow (D=384, 10 Hz grid)")
    ax.legend()
    fig.savefig(path, dpi=110, bbox_inches="tight")


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    with threadpool_limits(limits=1):
        cases = bench_dtw(rng)
        scaling = bench_pairing_scaling()
    plot_scaling(scaling, OUT / "dtw_pairing_scaling.png")
    ratio = min(c["ratio"] for c in cases)
    result = {
        "name": "dtw",
        "ratio": ratio,
        "ratio_definition": "tslearn.metrics.dtw best time / ours, min over D x T",
        "target": 10.0,
        "all_paths_identical": all(c["identical_path"] for c in cases),
        "blas_threads": 1,
        "cases": cases,
        "pairing_scaling": scaling,
        "scaling_plot": str(OUT / "dtw_pairing_scaling.png"),
    }
    (OUT / "dtw.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"dtw: ratio={ratio:.2f} (tslearn.metrics.dtw time / ours, min over D x T)")


if __name__ == "__main__":
    main()
