"""Marvin conversion from 1280x720 cameras, JPEG decoded at reduced scale vs full size -> outputs/bench/jpeg_scale.json.

Tianji Marvin teleop cameras record 1280x720 (docs/formats/public_sources.md); the converter writes 224x224.
Since it decodes each frame at the coarsest of libjpeg's DCT scales that still covers the output
(``ImageStream.decode(i, min_hw=...)``: 640x360 here), the source decode costs about half. Arms, on
the same files, one worker, the converter's defaults (libsvtav1):

* ``ours``: ``umibridge convert marvin`` as shipped;
* ``baseline``: the same conversion with every frame decoded at full size (``min_hw`` dropped), the
  converter before this change.

The headline ``ratio`` is baseline time / ours over whole conversions (2 x 10 s episodes, 3 cameras,
JPEG quality 90 = the teleop recorder's), under the bench contract (benchmarks/timing.py: >= 2 s per
round, 5 interleaved rounds, median round ratio). Beside it, once each: the frame path alone (decode
+ crop-and-resize of one camera's frames on one thread) at quality 90 and at 50 (the public Tianji
schema's compressed copy), and how close the two paths' 224x224 frames are (PSNR, dB). Both arms
encode the same number of frames with the same encoder; the reduced decode skips at most 3/4 of
the IDCT and colour work, so a ratio above ``MAX_RATIO`` is impossible and fails.
"""

from __future__ import annotations

import functools
import itertools
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_convert import RES, source_options, write_marvin
from timing import check, compare  # benchmarks/timing.py: the bench contract

from umibridge.io import atomic_write_json

ROOT = Path(__file__).resolve().parents[1]
HW = (720, 1280)  # the Tianji Marvin cameras' size
EPISODES, FRAMES = 2, 300  # 2 x 10 s at 30 fps
QUALITY = 90  # umibridge.formats.marvin_teleop.JPEG_QUALITY, the recorder's
PAN = 4  # pixels per frame
MAX_RATIO = 2.5  # the encode is the same in both arms: only the source decode can shrink


@functools.cache
def _scene(h: int, w: int, camera: int) -> np.ndarray:
    """A textured scene wider than the frame: smooth colour fields plus sensor-like noise."""
    rng = np.random.default_rng(camera)
    yy, xx = np.mgrid[0:h, 0 : w + PAN * FRAMES].astype(np.float32)
    img = np.stack([128 + 90 * np.sin(xx / 41 + camera), 128 + 90 * np.cos(yy / 29), 128 + 60 * np.sin((xx + yy) / 53)],
                   -1)
    return np.clip(img + rng.normal(0, 5, (*xx.shape, 1)), 0, 255).astype(np.uint8)


def camera_image(h: int, w: int, i: int, camera: int) -> np.ndarray:
    """Frame ``i`` of a camera panning over its scene (JPEG must code real detail in every frame)."""
    return np.ascontiguousarray(_scene(h, w, camera)[:, PAN * (i % FRAMES): PAN * (i % FRAMES) + w])


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255**2 / mse)


def frame_path_figures(quality: int) -> dict:
    """One camera's frame path (decode + crop-resize to RES) at both scales, once each, one thread."""
    from umibridge.converters.frames import resize_frame
    from umibridge.formats.marvin_teleop import ImageStream, encode_jpeg

    hw = tuple(int(v) for v in RES.split("x"))
    originals = [camera_image(*HW, i, 0) for i in range(30)]
    stream = ImageStream(np.arange(30), [encode_jpeg(img, quality) for img in originals], HW[1], HW[0])
    out: dict = {"quality": quality}
    for arm, min_hw in (("full_size", None), ("reduced", hw)):
        t0, n, frames = time.perf_counter(), 0, []
        while time.perf_counter() - t0 < 2.0:  # >= 2 s of work per arm
            frames = [resize_frame(stream.decode(i, min_hw=min_hw), hw) for i in range(30)]
            n += 30
        out[f"{arm}_ms_per_frame"] = round(1e3 * (time.perf_counter() - t0) / n, 3)
        out[f"{arm}_psnr_vs_original_db"] = round(float(np.mean(
            [psnr(f, resize_frame(o, hw)) for f, o in zip(frames, originals, strict=True)])), 2)
        out[f"_{arm}"] = frames
    out["psnr_reduced_vs_full_size_db"] = round(float(np.mean(
        [psnr(a, b) for a, b in zip(out.pop("_full_size"), out.pop("_reduced"), strict=True)])), 2)
    out["speedup"] = round(out["full_size_ms_per_frame"] / out["reduced_ms_per_frame"], 3)
    return out


def main() -> None:
    import torch

    import umibridge.formats.marvin_teleop as mt
    from umibridge import converters
    from umibridge.converters import make_config

    torch.set_num_threads(1)
    import lerobot.datasets.aggregate  # noqa: F401 - one-time import cost, not per-frame work
    import lerobot.datasets.lerobot_dataset  # noqa: F401

    reduced_decode = mt.ImageStream.decode

    def full_size_decode(self, i, min_hw=None):  # the converter before reduced decoding
        return reduced_decode(self, i)

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        raw = d / "raw" / "marvin"
        write_marvin(raw / "fold/s000", EPISODES, FRAMES, hw=HW, image=camera_image, jpeg_quality=QUALITY)
        attempts = itertools.count()

        def convert(decode) -> int:
            mt.ImageStream.decode = decode
            try:
                fig = converters.run(make_config("marvin", raw, d / f"out-{next(attempts)}" / "marvin", resolution=RES,
                                                 vcodec="libsvtav1", **source_options("marvin")))
            finally:
                mt.ImageStream.decode = reduced_decode
            return fig["frames"]

        convert(reduced_decode)  # warm-up of both arms (allocators, page cache, first-use imports): not timed
        convert(full_size_decode)
        timed = compare(ours=lambda: convert(reduced_decode), baseline=lambda: convert(full_size_decode), calls=1)
    ratio = check(timed["ratio"], high=MAX_RATIO, why="both arms encode the same frames; only the decode shrinks")
    record = {"source_hw": list(HW), "output": RES, "episodes": EPISODES, "frames_per_episode": FRAMES,
              "jpeg_quality": QUALITY, "cameras": 3, **timed, "ratio": round(ratio, 3),
              "ratio_means": "median over 5 interleaved rounds of full-size-decode conversion time over ours",
              "frame_path": [frame_path_figures(q) for q in (QUALITY, 50)]}
    atomic_write_json(ROOT / "outputs" / "bench" / "jpeg_scale.json", record)
    for f in record["frame_path"]:
        print(f"  frame path, quality {f['quality']}: {f['full_size_ms_per_frame']} -> {f['reduced_ms_per_frame']} ms "
              f"per frame ({f['speedup']}x); 224x224 frames {f['psnr_reduced_vs_full_size_db']} dB from the full-size "
              f"path; from the pre-JPEG image {f['full_size_psnr_vs_original_db']} vs "
              f"{f['reduced_psnr_vs_original_db']} dB")
    rounds = timed["ratios"]
    print(f"jpeg_scale: ratio={record['ratio']} (Marvin 1280x720 -> {RES} conversion time, full-size JPEG decode over "
          f"reduced-scale decode; rounds {min(rounds):.3f}-{max(rounds):.3f})")


if __name__ == "__main__":
    main()
