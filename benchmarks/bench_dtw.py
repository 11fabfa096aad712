"""DTW speed: our GEMM-cost + numba DP vs tslearn.metrics.dtw, and pairing wall time as groups grow.

ratio = tslearn time / ours (the median over 5 interleaved rounds of >= 2 s per arm, full DTW incl. the
cost matrix and the backtrack; benchmarks/timing.py), the SMALLEST over D in {384, 768} x T in {300, 900},
BLAS pinned to one thread (threadpoolctl), with the warping path checked identical to
tslearn.metrics.dtw_path in every case. Writes outputs/bench/dtw.json and outputs/bench/dtw_pairing_scaling.png.
"""

import json
import tempfile
import time
from pathlib import Path

import numpy as np
from pairing_sim import make_sim_world  # benchmarks/pairing_sim.py: the simulated pairing world
from threadpoolctl import threadpool_limits
from timing import check, compare  # benchmarks/timing.py: the bench contract
from tslearn.metrics import dtw as tslearn_dtw
from tslearn.metrics import dtw_path as tslearn_dtw_path

from umibridge.pairing import pairing
from umibridge.pairing.config_pairing import PairConfig
from umibridge.pairing.dtw import dtw

OUT = Path("outputs/bench")
# Both arms fill the same T x T table; ours builds the cost matrix with one GEMM (BLAS on one thread,
# ~50 GFLOP/s at best) where tslearn computes each cell's distance in a compiled loop (~1-2 GFLOP/s):
# a ratio above 200 would mean a cell was skipped, not computed faster.
MAX_RATIO = 200.0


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
            timed = compare(ours=lambda a=a, b=b: (dtw(a, b), 1)[1],
                            baseline=lambda a=a, b=b: (tslearn_dtw(a, b), 1)[1])
            ms = {k: 1e3 / timed[f"{k}_throughput"]["median"] for k in ("baseline", "ours")}
            cases.append({"D": d, "T": t, "identical_path": identical, "distance_rel_err": rel_err,
                          "tslearn_median_ms": ms["baseline"], "ours_median_ms": ms["ours"], **timed})
            print(
                f"  D={d} T={t}: tslearn {ms['baseline']:.1f} ms, ours {ms['ours']:.2f} ms, "
                f"x{timed['ratio']:.1f} (rounds {min(timed['ratios']):.1f}-{max(timed['ratios']):.1f}), "
                f"identical path {identical}"
            )
    return cases


def bench_pairing_scaling():
    """Wall time of the pair stage as groups grow (all-pairs DTW inside a group is quadratic in its size)."""
    rows = []
    for takes in (1, 2, 4, 8, 16, 32):  # the first run (1x1) warms imports and plotting up; not reported
        with tempfile.TemporaryDirectory() as tmp:
            world = make_sim_world(
                tmp, n_groups=2, takes_per_group=takes, extra_ego_per_group=0, ego_only_groups=0, dim=384, seed=takes
            )
            t0 = time.perf_counter()
            summary = pairing.run(PairConfig(datasets=world.datasets_dir, out=Path(tmp) / "out"), store=world.store)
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
    ax.plot(k, [r["wall_s"] for r in rows], "o-", label="pair stage wall time")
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
    ratio = check(min(c["ratio"] for c in cases), high=MAX_RATIO, why="see MAX_RATIO")
    if not all(c["identical_path"] for c in cases):
        raise SystemExit("dtw: a warping path differs from tslearn's; the timing compares different work")
    result = {
        "name": "dtw",
        "ratio": ratio,
        "ratio_definition": "tslearn.metrics.dtw time / ours (median of 5 interleaved rounds), min over D x T",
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
