"""EgoDex camera axes: the synthetic files read the way Apple's reprojection code reads real ones.

Apple's ``visualize_2d.py`` (and third-party EgoDex readers) take ``inv(T_camera) @ T_joint`` as
an OpenCV camera-frame point (z > 0 in front) and project it with ``cv2.projectPoints(p, 0, 0,
K, 0)``: no axis flip. A synthetic file in ARKit camera axes (z backwards) puts every hand
behind the camera under that reading.
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from umibridge.formats.egodex import FINGERTIPS

pytestmark = pytest.mark.slow


def project_like_apple(T_camera: np.ndarray, T_joint: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(pixels (N,2), depth (N,))`` of joint origins, as Apple's reprojection computes them."""
    import cv2

    p = (np.linalg.inv(T_camera) @ T_joint)[:, :3, 3]
    uv, _ = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K.astype(np.float64), np.zeros(5))
    return uv.reshape(-1, 2), p[:, 2]


def test_synthetic_hands_lie_in_front_of_the_camera_and_inside_the_image(tiny_raw):
    import av

    recs = [r for r in json.loads((tiny_raw / "ground_truth/index.json").read_text()) if r["source"] == "egodex"]
    joints = ["leftHand", "rightHand", *FINGERTIPS["left"], *FINGERTIPS["right"]]
    depth, inside, total = [], 0, 0
    for rec in recs:
        h5 = tiny_raw / rec["path"]
        with av.open(str(h5.with_suffix(".mp4"))) as c:
            w, h = c.streams.video[0].codec_context.width, c.streams.video[0].codec_context.height
        with h5py.File(h5, "r") as f:
            K, T_cam = f["camera/intrinsic"][()], f["transforms/camera"][()].astype(np.float64)
            for j in joints:
                uv, z = project_like_apple(T_cam, f[f"transforms/{j}"][()].astype(np.float64), K)
                depth.append(z)
                inside += int(((uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)).sum())
                total += len(uv)
    depth = np.concatenate(depth)
    assert (depth > 0.1).all() and (depth < 2.0).all(), (depth.min(), depth.max())  # a person's reach
    assert inside / total > 0.95, f"{inside} of {total} joint samples project inside the image"


def test_converted_hand_poses_are_in_opencv_camera_axes(tiny_datasets):
    import pyarrow.parquet as pq

    rows = [pq.read_table(p, columns=["observation.hand_pose"]).column(0).to_numpy(zero_copy_only=False)
            for p in sorted((tiny_datasets["datasets"] / "egodex/data").rglob("*.parquet"))]
    pose = np.stack(np.concatenate(rows))
    z = pose[:, [2, 11]]  # left and right wrist z in the camera frame
    assert (z > 0.1).all(), z.min()  # in front of the camera, as docs/conventions.md states
