"""Marvin teleop episodes (``<task>/<session>/episode_<NNNNNN>.hdf5``) -> LeRobot (``manipulation_features``).

* Raw streams come from :func:`umibridge.formats.marvin_teleop.read_marvin_episode` (one
  episode of compressed JPEGs in memory at most); its format errors map to named rejections.
* Every stream is aligned to the head camera's timestamps (the output frame k is head frame k
  when ``fps`` equals the file's nominal rate; otherwise the grid ``t0 + k / fps`` with nearest
  head frames). Joints are interpolated linearly in joint space and then sent through the real
  ``pymarvin`` forward kinematics: FK costs ~33 us per call (measured), so it runs at the camera
  rate, not the 100+ Hz arm rate. Gripper widths interpolate linearly; wrist images take the
  nearest timestamp.
* End effector = ``T_body_base[arm] @ FK(qpos) @ T_flange_tcp`` in the robot body frame;
  degrees -> radians and millimetres -> metres.
* ``@fps`` must agree with the head camera's timestamps and gripper widths stay inside the gripper's
  opening range (:func:`check_camera_rate`, :func:`check_gripper_range`), as joints inside their limits.
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path

import numpy as np

from umibridge.converters.base import Converter, Episode, EpisodeRef, RejectedEpisode, worst_outside
from umibridge.converters.checks import check_finite, check_fps, check_intrinsics, check_rigid
from umibridge.converters.columns import manipulation_columns
from umibridge.converters.frames import decode_cameras_ahead, resize_frame
from umibridge.converters.marvin.config_marvin import MarvinConfig
from umibridge.converters.names import natural_key, rel
from umibridge.converters.registry import register_converter
from umibridge.converters.resample import nearest_indices, resample_grid
from umibridge.formats.marvin_teleop import (
    CAMERA_FPS_RANGE,
    FPS_TOLERANCE,
    MarvinFormatError,
    measured_rate_hz,
    read_marvin_episode,
)
from umibridge.formats.umi_zarr import gripper_width_range_m
from umibridge.geometry import ARM_ORDER
from umibridge.io import sha256_file
from umibridge.robots.marvin.kinematics import MarvinKinematics
from umibridge.schema import CAMERA_ROLES, image_key, manipulation_features


@lru_cache(maxsize=8)
def _sha256(path: str) -> str:
    return sha256_file(path)


@register_converter
class MarvinConverter(Converter):
    """Tianji Marvin bimanual teleop logs."""

    name = "marvin"
    # 6: @fps checked against the head camera's timestamps, gripper widths against the gripper's range (valid
    # episodes convert as in 5; the bump re-checks units committed under 5); 5: JPEGs decoded at the output's DCT
    # scale; 4: joint limits, calibration, fps checked
    version = "6"
    config_class = MarvinConfig
    robot_type = "tianji_marvin_ccs_m6"
    card_kind = "marvin_teleop"

    def features(self, cfg: MarvinConfig) -> dict:  # noqa: D102
        return manipulation_features(cfg.hw)

    def config_extras(self, cfg: MarvinConfig) -> dict:  # noqa: D102
        p = cfg.kinematics_path
        return {"kinematics_sha256": _sha256(str(p)) if p.is_file() else None}

    def discover(self, cfg: MarvinConfig) -> list[EpisodeRef]:  # noqa: D102
        refs = []
        for h5 in Path(cfg.src).rglob("episode_*.hdf5"):
            name = rel(h5, cfg.src)
            refs.append(EpisodeRef(f"marvin:{name[: -len('.hdf5')]}", name, (name,)))
        return sorted(refs, key=lambda r: natural_key(r.episode_id))

    def load(self, ref: EpisodeRef, cfg: MarvinConfig) -> Episode:  # noqa: D102
        path = Path(cfg.src) / ref.source_file
        try:
            ep = read_marvin_episode(path)
        except MarvinFormatError as e:
            raise RejectedEpisode(e.reason, str(e)) from None
        except OSError as e:
            raise RejectedEpisode("truncated_hdf5", f"{path.name}: {e}") from None
        check_fps("@fps", ep.fps)
        for cam, c in ep.cameras.items():
            check_intrinsics(f"cameras/{cam}/K", c.K)
            check_finite(f"cameras/{cam}/dist", np.asarray(c.dist)[None], reason="bad_intrinsics")
            check_rigid(f"cameras/{cam}/{'T_flange_cam' if c.mount == 'flange' else 'T_body_cam'}", c.T_mount_cam)
        kin = self._kinematics(ep, cfg)
        check_joint_limits(ep.qpos, kin)
        check_gripper_range(ep.width)

        head_ns = np.asarray(ep.images["head"].timestamp_ns, dtype=np.int64)
        if len(head_ns) < 2:
            raise RejectedEpisode("too_short", f"{len(head_ns)} head frames")
        check_camera_rate(ep.fps, head_ns)
        t0 = head_ns[0]
        head_t = (head_ns - t0) / 1e9
        if abs(ep.fps - cfg.fps) < 1e-3:
            query, head_idx = head_t, np.arange(len(head_t))
        else:
            query = resample_grid(head_t[-1], cfg.fps)
            head_idx = nearest_indices(head_t, query)
        tol = cfg.coverage_tolerance_s
        # No monotonicity check: read_marvin_episode rejects any clock that is not strictly increasing int64
        # (MarvinEpisode.validate), and ns -> s keeps the order within 2**23 s (97 days) of t0.
        streams = {"observations/arms": ep.arms_t, "observations/grippers": ep.grippers_t}
        streams |= {f"images/{c}": ep.images[c].timestamp_ns for c in CAMERA_ROLES if c != "head"}
        stream_t = {name: (ns - t0) / 1e9 for name, ns in streams.items()}
        for name, t in stream_t.items():
            if len(t) < 2 or t[0] > query[0] + tol or t[-1] < query[-1] - tol:
                span = f"[{t[0]:.3f}, {t[-1]:.3f}]" if len(t) else "empty"
                raise RejectedEpisode("stream_length_mismatch",
                                      f"{name} covers {span} s, head camera [{query[0]:.3f}, {query[-1]:.3f}] s")
        arm_t, grip_t = stream_t["observations/arms"], stream_t["observations/grippers"]
        q_deg = np.stack([np.interp(query, arm_t, ep.qpos[:, j]) for j in range(14)], -1)
        check_finite("qpos", q_deg)
        q_rad = np.deg2rad(q_deg)
        T = {arm: kin.fk_batch(arm, q_rad[:, 7 * a: 7 * a + 7]) for a, arm in enumerate(ARM_ORDER)}
        g = {arm: np.interp(query, grip_t, ep.width[:, a]) / 1000.0 for a, arm in enumerate(ARM_ORDER)}
        wrist_idx = {c: nearest_indices(stream_t[f"images/{c}"], query) for c in ("left_wrist", "right_wrist")}
        frame_idx = {"head": head_idx, **wrist_idx}
        identity = {
            "task_name": ep.task_name, "scene": ep.scene, "operator": ep.operator, "session": ep.session,
            "success": bool(ep.success), "source_fps": float(ep.fps), "source_frames": int(len(head_ns)),
            "kinematics_config": ep.kinematics_config, "kinematics_config_sha256": ep.kinematics_config_sha256,
        }
        return Episode(ref=ref, task=ep.task, identity=identity, columns=manipulation_columns(T, g),
                       images=lambda: _frames(ep, frame_idx, cfg.hw))

    @staticmethod
    def _kinematics(ep, cfg: MarvinConfig):
        given = cfg.kinematics_path
        named = given.parent / Path(ep.kinematics_config).name
        path = named if named.is_file() else given
        if not path.is_file():
            raise RejectedEpisode("kinematics_config_mismatch", f"{ep.kinematics_config} not found beside {given}")
        if ep.kinematics_config_sha256 and _sha256(str(path)) != ep.kinematics_config_sha256:
            raise RejectedEpisode("kinematics_config_mismatch",
                                  f"{path.name} sha256 differs from the file's @kinematics_config_sha256")
        T_body_base = np.asarray(ep.T_body_base, dtype=np.float64)
        check_finite("robot/T_body_base", T_body_base, reason="bad_shape")
        check_rigid("robot/T_body_base", T_body_base)
        check_rigid("robot/T_flange_tcp", ep.T_flange_tcp)
        return MarvinKinematics(path, mounts={"left": T_body_base[0], "right": T_body_base[1]},
                                tool=np.asarray(ep.T_flange_tcp, dtype=np.float64))


def check_joint_limits(qpos_deg: np.ndarray, kin) -> None:
    """Raise ``joint_out_of_limits`` naming the worst joint sample outside the kinematics config's range.

    The measured joints of a real arm never leave its hardware range, so a sample outside it is a
    corrupt log or a file of another robot; FK would still turn it into a plausible-looking pose.
    """
    for a, arm in enumerate(ARM_ORDER):
        lim = kin.limits[arm]
        lo, hi = np.rad2deg(lim.lower), np.rad2deg(lim.upper)
        q = np.asarray(qpos_deg[:, 7 * a: 7 * a + 7], dtype=np.float64)
        if (worst := worst_outside(q, lo, hi)) is not None:
            (i, j), n_out = worst
            raise RejectedEpisode(
                "joint_out_of_limits",
                f"observations/arms/qpos: {arm} J{j + 1} = {q[i, j]:g} deg at sample {i}, limit "
                f"[{lo[j]:g}, {hi[j]:g}] deg ({n_out} samples out of range)")


def check_camera_rate(fps: float, head_ns: np.ndarray) -> None:
    """Raise ``fps_mismatch`` for an ``@fps`` the head camera does not run at, ``bad_fps`` for one no camera rig does.

    Why: ``@fps`` decides the output clock (equal to ``--fps``: head frame k is output frame k), so a
    corrupt value converted silently: ``@fps = 1000`` on a 30 Hz camera resampled its 403 frames onto 402.
    The head camera's own timestamps say what it ran at (:func:`measured_rate_hz`).
    """
    measured = measured_rate_hz(head_ns)
    if abs(fps - measured) > FPS_TOLERANCE * measured:
        raise RejectedEpisode("fps_mismatch", f"@fps = {fps:g} Hz, but the head camera's timestamps run at "
                                              f"{measured:.4g} Hz (median interval of {len(head_ns)} frames; "
                                              f"tolerance {FPS_TOLERANCE:.0%})")
    lo, hi = CAMERA_FPS_RANGE
    if not lo <= fps <= hi:  # the timestamps agree, but no camera rig of this kind runs at that rate
        raise RejectedEpisode("bad_fps", f"@fps = {fps:g} Hz (the head camera's timestamps agree), expected a "
                                         f"camera rate in [{lo:g}, {hi:g}] Hz")


def check_gripper_range(width_mm: np.ndarray) -> None:
    """Raise ``gripper_out_of_range`` naming the worst measured width outside the UMI gripper's opening range.

    The range is the robot's gripper config (``MarvinSafetyConfig.gripper_max_width_m`` and its slack,
    whose defaults are :data:`~umibridge.formats.umi_zarr.GRIPPER_MAX_WIDTH_M` and
    :data:`~umibridge.formats.umi_zarr.GRIPPER_RANGE_SLACK_M`): a width of 1e6 mm or -500 mm is a
    corrupt log or a unit mix-up, and would be written as a 1000 m or -0.5 m opening.
    """
    lo, hi = (1000.0 * v for v in gripper_width_range_m())
    w = np.asarray(width_mm, dtype=np.float64)
    if (worst := worst_outside(w, lo, hi)) is not None:
        (i, a), n_out = worst
        raise RejectedEpisode(
            "gripper_out_of_range",
            f"observations/grippers/width: {ARM_ORDER[a]} = {w[i, a]:g} mm at sample {i}, the gripper opens "
            f"[{lo:g}, {hi:g}] mm ({n_out} samples out of range)")


def _frames(ep, frame_idx: dict[str, np.ndarray], hw: tuple[int, int]) -> Iterator[dict[str, np.ndarray]]:
    """Decode the cameras' JPEGs on one thread per camera (:func:`decode_cameras_ahead`).

    Each frame decodes at the coarsest JPEG scale that still covers ``hw`` (``ImageStream.decode``'s
    ``min_hw``): a 1280x720 camera at a 224x224 output decodes at 640x360, in 37-47 % less time per frame
    (benchmarks/bench_jpeg_scale.py).
    """
    cams = {image_key(cam): cam for cam in frame_idx}

    def decode(key: str, indices: list[int]) -> list[np.ndarray]:
        try:
            return [resize_frame(ep.images[cams[key]].decode(i, min_hw=hw), hw) for i in indices]
        except MarvinFormatError as e:
            raise RejectedEpisode(e.reason, f"images/{cams[key]}: {e}") from None

    yield from decode_cameras_ahead({key: frame_idx[cam] for key, cam in cams.items()}, decode)
