"""Where a conversion's CPU goes beyond the encode and the source decode, and what that allows.

A diagnostic beside ``bench_convert.py`` (same inputs, same converter defaults), not a ``make bench``
ratio: it answers how high ``of_ceiling`` can go on this machine. Per source, medians of ``--rounds``
rounds, each round converting then running the encode-alone and decode-alone arms in the same process:

* ``check``: CPU of the unit's decode check of every frame (``writer._count_decoded``, per thread);
* ``writer``: LeRobot's own writer beyond our encoder (``add_frame`` and ``save_episode`` minus
  ``feed_frame`` / ``finish_episode``, plus ``create`` and ``finalize``; main-thread CPU);
* ``assemble``: merging the units into the dataset and validating it.

``of_ceiling`` >= 0.9 needs the conversion's wall time within 1/0.9 of the zero-overhead time
``(E + D) / cores``, i.e. at most ``(E + D) * (b / (0.9 * cores) - 1)`` CPU-s beyond the encode E and
decode D if the cores are ``b`` busy on average. The record gives that budget at ``b = cores`` (every
core busy at every instant) and at the cores the encoder alone keeps busy, and the ``of_ceiling`` a
converter would reach whose only overheads were these three. Writes outputs/bench/convert_overheads.json.
"""

from __future__ import annotations

import argparse
import collections
import functools
import itertools
import os
import tempfile
import time
from pathlib import Path
from statistics import median

import bench_convert as bench

from umibridge.io import atomic_write_json

ROOT = Path(__file__).resolve().parents[1]
TARGET = 0.9


def instrument() -> collections.Counter:
    """Wrap the measured calls; returns the counter of CPU seconds they add to (cleared per round)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from umibridge.converters import pipeline, writer

    cpu: collections.Counter = collections.Counter()

    def wrap(owner, name: str, label: str, classmethod_: bool = False) -> None:
        fn = getattr(owner, name).__func__ if classmethod_ else getattr(owner, name)

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            c0 = time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                cpu[label] += time.thread_time() - c0

        setattr(owner, name, classmethod(timed) if classmethod_ else timed)

    wrap(LeRobotDataset, "create", "writer", classmethod_=True)
    for name in ("add_frame", "save_episode", "finalize"):
        wrap(LeRobotDataset, name, "writer")
    wrap(writer.EpisodeVideoEncoder, "feed_frame", "ours_in_writer")  # inside add_frame
    wrap(writer.EpisodeVideoEncoder, "finish_episode", "ours_in_writer")  # inside save_episode
    wrap(writer, "_count_decoded", "check")  # on the check threads
    wrap(pipeline, "assemble", "assemble")
    return cpu


def main() -> None:
    import torch

    from umibridge import converters
    from umibridge.converters import make_config

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    rounds = parser.parse_args().rounds
    torch.set_num_threads(1)
    cpu = instrument()
    cores = len(os.sched_getaffinity(0))
    rows: dict[str, list[dict[str, float]]] = collections.defaultdict(list)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        sources = bench.write_inputs(d / "raw")
        runs = itertools.count()

        def convert(name: str) -> tuple[float, float]:
            t0, c0 = time.perf_counter(), bench.cpu_s()
            converters.run(make_config(name, d / "raw" / name, d / f"out-{next(runs)}" / name, resolution=bench.RES,
                                       vcodec=bench.HEADLINE[0], **bench.source_options(name)))
            return time.perf_counter() - t0, bench.cpu_s() - c0

        frames = {}
        for name in sources:  # warm-up conversion (first-use imports, page cache); frames decoded once
            convert(name)
            frames[name], _ = bench.load_frames(name, d / "raw" / name, bench.HEADLINE[0])
        for _ in range(rounds):
            for name in sources:
                cpu.clear()
                wall, total = convert(name)
                spent = dict(cpu)
                alone = bench.encode_frames(name, d / "raw" / name, frames[name], d / f"alone-{next(runs)}" / name,
                                            bench.HEADLINE[0])
                _, decode = bench.load_frames(name, d / "raw" / name, bench.HEADLINE[0])
                rows[name].append({"convert_s": wall, "convert_cpu_s": total, "encode_s": alone["encode_s"],
                                   "encode_cpu_s": alone["encode_cpu_s"], "decode_cpu_s": decode["decode_cpu_s"],
                                   "check": spent.get("check", 0.0), "assemble": spent.get("assemble", 0.0),
                                   "writer": spent.get("writer", 0.0) - spent.get("ours_in_writer", 0.0)})
    per_source = {name: {k: round(median(r[k] for r in rs), 3) for k in rs[0]} for name, rs in rows.items()}
    total = {k: sum(v[k] for v in per_source.values()) for k in next(iter(per_source.values()))}
    work = total["encode_cpu_s"] + total["decode_cpu_s"]  # E + D
    zero_s = sum(bench.zero_overhead_s(v, cores) for v in per_source.values())
    named = total["check"] + total["writer"] + total["assemble"]
    encoder_busy = total["encode_cpu_s"] / total["encode_s"]

    def budget(busy: float) -> float:
        return work * (busy / (TARGET * cores) - 1)

    def bound(busy: float) -> float:
        return work * busy / (cores * (work + named))

    record = {"cores": cores, "rounds": rounds, "sources": per_source,
              "of_ceiling": round(zero_s / total["convert_s"], 3),
              "extra_cpu_s": round(total["convert_cpu_s"] - work, 3), "named_overheads_cpu_s": round(named, 3),
              "encoder_alone_cores_busy": round(encoder_busy, 3),
              f"budget_cpu_s_for_{TARGET}": {"all_cores_busy": round(budget(cores), 3),
                                             "encoder_alone_busy": round(budget(encoder_busy), 3)},
              "of_ceiling_bound_with_named_overheads_only": {"all_cores_busy": round(bound(cores), 3),
                                                             "encoder_alone_busy": round(bound(encoder_busy), 3)}}
    atomic_write_json(ROOT / "outputs" / "bench" / "convert_overheads.json", record)
    for name, v in per_source.items():
        print(f"  {name}: convert {v['convert_s']} s; CPU-s: encode {v['encode_cpu_s']}, decode {v['decode_cpu_s']}, "
              f"check {v['check']}, LeRobot writer {v['writer']}, assembly {v['assemble']}")
    print(f"convert_overheads: of_ceiling {record['of_ceiling']}; check + LeRobot writer + assembly {named:.2f} CPU-s "
          f"against a budget of {budget(cores):.2f} (every core busy) / {budget(encoder_busy):.2f} (the encoder's "
          f"{encoder_busy:.2f} cores) for {TARGET}; bound {bound(cores):.3f} / {bound(encoder_busy):.3f}")


if __name__ == "__main__":
    main()
