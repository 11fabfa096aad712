"""Frame helpers of the image streams: decoding cameras ahead on threads, crop-and-resize, PyAV frames to RGB."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import cv2
import numpy as np

DECODE_BLOCK = 16  # output frames per camera decoded per task: 2 blocks in flight = 32 frames per camera in memory


def decode_cameras_ahead(
    source_index: dict[str, np.ndarray], decode: Callable[[str, list[int]], list[np.ndarray]],
    block: int = DECODE_BLOCK,
) -> Iterator[dict[str, np.ndarray]]:
    """Per-frame ``{camera: image}`` dicts, decoding each camera on its own thread one block ahead.

    JPEG-XL (imagecodecs) and JPEG (OpenCV) decoders release the GIL, so the cameras decode in
    parallel while the caller hands the previous block to the encoders: on 2 cores, 90 JPEG-XL
    frames decode in 0.058 s on 3 threads against 0.102 s on one (measured), and with the decode
    on the caller's thread a one-worker HiFi-UMI conversion was bound by that one thread (67% of
    its samples). A source frame picked several times in a block (resampling to a higher rate, a
    camera slower than the output) is decoded once.

    Args:
        source_index: camera name -> source frame of each output frame (equal lengths); the names
            are the keys of every yielded dict.
        decode: ``decode(camera, indices)`` returns the images of the distinct, sorted source
            ``indices``; it must be thread-safe across cameras (two blocks of one camera may run at once).
        block: output frames per decode task.

    Raises:
        Whatever ``decode`` raises (e.g. ``RejectedEpisode``), at the block where it happened.
    """
    cameras = list(source_index)
    n_frames = len(source_index[cameras[0]]) if cameras else 0
    if n_frames <= 0:
        return

    def decode_block(cam: str, start: int) -> list[np.ndarray]:
        uniq, inverse = np.unique(source_index[cam][start:start + block], return_inverse=True)
        images = decode(cam, uniq.tolist())
        return [images[j] for j in inverse]

    with ThreadPoolExecutor(max_workers=len(cameras), thread_name_prefix="umibridge-decode") as pool:

        def submit(start: int) -> dict[str, Any]:
            return {cam: pool.submit(decode_block, cam, start) for cam in cameras}

        pending = submit(0)
        for start in range(0, n_frames, block):
            current, pending = pending, (submit(start + block) if start + block < n_frames else None)
            frames = {cam: future.result() for cam, future in current.items()}
            for j in range(min(block, n_frames - start)):
                yield {cam: frames[cam][j] for cam in cameras}


def resize_frame(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Centre-crop to the target aspect ratio, then area-resize (documented crop policy: no stretching)."""
    h, w = img.shape[:2]
    th, tw = hw
    if (h, w) == (th, tw):
        return np.ascontiguousarray(img)
    # Crop the longer side so the aspect matches: a 1920x1080 EgoDex frame keeps its central 1080x1080.
    if w * th > h * tw:
        cw = int(round(h * tw / th))
        x0 = (w - cw) // 2
        img = img[:, x0 : x0 + cw]
    elif w * th < h * tw:
        ch = int(round(w * th / tw))
        y0 = (h - ch) // 2
        img = img[y0 : y0 + ch]
    interp = cv2.INTER_AREA if img.shape[0] > th else cv2.INTER_LINEAR
    return np.ascontiguousarray(cv2.resize(img, (tw, th), interpolation=interp))


def video_frame_to_rgb(frame, hw: tuple[int, int]) -> np.ndarray:
    """A decoded PyAV frame as ``(H, W, 3)`` uint8 RGB at ``hw``, with :func:`resize_frame`'s crop policy.

    The frame is scaled in its own pixel format (yuv420p for mp4) to the smallest size that covers
    ``hw``, converted to RGB at that size, then centre-cropped. Converting the full frame to RGB and
    area-resizing it afterwards cost 4.3 ms per 1920x1080 frame against 0.7 ms (0.8 against 0.3 ms
    at 640x360; measured), with the same colours: converting after an RGB-space scale instead was
    1 level further off in red and blue. Scaling before cropping moves the crop edge by under one
    output pixel.
    """
    th, tw = hw
    h, w = frame.height, frame.width
    if (h, w) != (th, tw):
        scale = max(th / h, tw / w)
        sh, sw = max(th, int(round(h * scale))), max(tw, int(round(w * scale)))
        frame = frame.reformat(width=sw, height=sh, interpolation="AREA" if scale < 1 else "BILINEAR")
    img = frame.to_ndarray(format="rgb24")
    y0, x0 = (img.shape[0] - th) // 2, (img.shape[1] - tw) // 2
    return np.ascontiguousarray(img[y0 : y0 + th, x0 : x0 + tw])
