"""Marvin teleop episode HDF5 (schema v1, ``umibridge.marvin_teleop``): writer and reader.

The contract is docs/formats/marvin_teleop.md. Units are the vendor SDK's: joints in DEGREES,
gripper widths and lengths in MILLIMETRES, except the 4x4 calibration transforms (metres).
Every 14-vector is ``left 7 | right 7`` (arm A = SDK serial 0 = left). Streams are timestamped
independently (int64 ns since episode start) and have different lengths.

The synthetic world, the converter and the deploy recorder all use :func:`write_marvin_episode`
and :func:`read_marvin_episode`, so the three stay in step with one schema.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from umibridge.io import atomic_path

FORMAT = "umibridge.marvin_teleop"
SCHEMA_VERSION = 1
CAMERAS = ("head", "left_wrist", "right_wrist")
CAMERA_MODELS = ("pinhole", "fisheye_kb4")
ROBOT_CONFIG = "tianji_marvin_ccs_m6"
JPEG_QUALITY = 90  # the frames' JPEG quality (synthetic world and teleop recorder alike)
CAMERA_FPS_RANGE = (1.0, 240.0)
"""Plausible ``@fps`` of the camera rig, Hz: UVC and RealSense colour modes run 6-90 fps; 240 leaves a x2.5 margin."""
FPS_TOLERANCE = 0.15
"""Largest relative gap between ``@fps`` and the head camera's measured rate (:func:`measured_rate_hz`).

The synthetic world's trigger jitter (4 % of a period per timestamp, ``umibridge.synth.sources``) puts the
measured rate within 13 % of 30 Hz for 4 frames (worst of 2,000 draws), 3.5 % for 30 and 0.8 % for 400;
a camera declared 30 Hz that delivers 25 is 20 % off, one declared 1000 Hz is 97 % off."""


class MarvinFormatError(ValueError):
    """A file does not follow the Marvin teleop schema (missing key, wrong shape, dtype or version).

    Args:
        reason: the converter rejection this fault maps to, one of
            :data:`umibridge.converters.base.REJECTION_REASONS` (``"missing_key"``, ``"bad_shape"``,
            ``"non_monotonic_timestamps"``, ...).
        message: what is wrong, naming the key, stream or frame; ``str(error)`` is this text.

    Attributes:
        reason: as given, so callers need not parse ``message``.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason

    def __reduce__(self):
        # The default rebuilds from ``args`` (the message alone) and would fail; multiprocessing pickles a
        # worker's exception to send it back.
        return type(self), (self.reason, str(self))


@dataclass
class CameraCalibration:
    """Intrinsics and mounting of one camera.

    Attributes:
        K: (3,3) intrinsic matrix, pixels.
        dist: (4,) distortion: zeros for ``pinhole``, Kannala-Brandt k1..k4 for ``fisheye_kb4``
            (OpenCV ``cv2.fisheye`` model).
        model: ``"pinhole"`` or ``"fisheye_kb4"``.
        T_mount_cam: (4,4) camera-to-mount transform, metres, OpenCV camera axes (x right, y down,
            z forward). The mount is the robot BODY for ``head`` (``T_body_cam``) and the arm's
            FLANGE for the wrists (``T_flange_cam``).
    """

    K: np.ndarray
    dist: np.ndarray
    model: str
    T_mount_cam: np.ndarray

    @property
    def mount(self) -> str:
        """``"body"`` or ``"flange"``."""
        return "flange" if self.model == "fisheye_kb4" else "body"


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> np.ndarray:
    """One RGB uint8 frame as a 1-D uint8 JPEG, BGR-encoded by ``cv2.imencode`` as :class:`ImageStream` stores it.

    Raises:
        RuntimeError: OpenCV could not encode the frame.
    """
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.reshape(-1)


@dataclass
class ImageStream:
    """One camera's frames: ``jpeg[i]`` is a 1-D uint8 JPEG (BGR-encoded by ``cv2.imencode``)."""

    timestamp_ns: np.ndarray
    jpeg: list[np.ndarray]
    width: int
    height: int

    def decode(self, i: int, min_hw: tuple[int, int] | None = None) -> np.ndarray:
        """Frame ``i`` as (H,W,3) uint8 RGB.

        Args:
            i: frame index.
            min_hw: the smallest ``(height, width)`` the caller needs (the converter's output size).
                With it, the JPEG is decoded at the coarsest of libjpeg's DCT scales (1/2, 1/4, 1/8)
                whose image still covers ``min_hw`` (:func:`jpeg_reduction`), so a 1280x720 frame
                for a 224x224 output decodes at 640x360. None: at full size.
        """
        import cv2

        buf = np.asarray(self.jpeg[i], dtype=np.uint8)
        scale = 1 if min_hw is None else jpeg_reduction(jpeg_frame_size(buf), min_hw)
        # Decoded straight to RGB: the same pixels as BGR + cvtColor, 0.25 against 0.35 ms per 224x224 frame.
        rgb = cv2.imdecode(buf, _rgb_at_scale()[scale])
        if rgb is None:
            raise MarvinFormatError("image_unreadable", f"frame {i} is not a decodable JPEG")
        return rgb


@functools.cache
def _rgb_at_scale() -> dict[int, int]:
    """``cv2.imdecode`` flags that decode to RGB at 1/1, 1/2, 1/4 and 1/8 of the stored size."""
    import cv2

    # IMREAD_REDUCED_COLOR_k is IMREAD_COLOR (BGR) plus a scale bit; OpenCV refuses BGR and RGB together,
    # so the scale bit (IMREAD_REDUCED_GRAYSCALE_k) goes with IMREAD_COLOR_RGB instead.
    return {1: cv2.IMREAD_COLOR_RGB, 2: cv2.IMREAD_REDUCED_GRAYSCALE_2 | cv2.IMREAD_COLOR_RGB,
            4: cv2.IMREAD_REDUCED_GRAYSCALE_4 | cv2.IMREAD_COLOR_RGB,
            8: cv2.IMREAD_REDUCED_GRAYSCALE_8 | cv2.IMREAD_COLOR_RGB}


# Start-of-frame markers (SOF0-SOF15 less DHT C4, JPG C8, DAC CC): they carry the image's height and width.
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def jpeg_frame_size(buf: np.ndarray) -> tuple[int, int] | None:
    """``(height, width)`` from a JPEG's frame header, without decoding it; None if no header is found.

    Walks the marker segments from SOI to the first start-of-frame marker (APPn/EXIF segments are
    skipped by their lengths). A corrupt file gets None, and is then decoded at full size, where it fails.
    """
    data = memoryview(buf.reshape(-1))
    n, pos = len(data), 2
    if n < 4 or data[0] != 0xFF or data[1] != 0xD8:
        return None
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD9:  # standalone markers: no length
            pos += 2
            continue
        length = (data[pos + 2] << 8) | data[pos + 3]
        if marker in _SOF_MARKERS:
            if pos + 9 > n:
                return None
            return (data[pos + 5] << 8) | data[pos + 6], (data[pos + 7] << 8) | data[pos + 8]
        pos += 2 + length
    return None


def jpeg_reduction(size_hw: tuple[int, int] | None, min_hw: tuple[int, int]) -> int:
    """The largest DCT scale-down (8, 4 or 2) after which ``size_hw`` still covers ``min_hw`` on both sides, else 1.

    Covering the output on both sides keeps the converter's crop-and-resize a downscale
    (``converters.frames.resize_frame``), and libjpeg's DCT scaling is itself a low-pass: 1280x720
    frames cropped and area-resized to 224x224 from their 1/2-scale decode are 49.4 dB (quality 90)
    and 52.5 dB (quality 50) PSNR from the full-size path's, in 5.2 against 8.2 ms and 3.0 against
    5.7 ms per frame (benchmarks/bench_jpeg_scale.py). Unknown size: 1.
    """
    if size_hw is None:
        return 1
    h, w = size_hw
    for scale in (8, 4, 2):
        if h >= scale * min_hw[0] and w >= scale * min_hw[1]:
            return scale
    return 1


@dataclass
class MarvinEpisode:
    """The raw streams of one teleop episode, in file units (deg, mm; calibration in metres).

    Attributes:
        task: instruction text.  task_name/scene/operator/session: labels.  success: outcome.
        fps: nominal camera rate (Hz).
        kinematics_config / kinematics_config_sha256: the ``.MvKDCfg`` the joints refer to.
        arms_t, qpos: measured joints, (Na,) int64 ns and (Na,14) float64 deg.
        grippers_t, width: measured openings, (Ng,) ns and (Ng,2) mm (left, right).
        cmd_t, qpos_cmd, width_cmd: commanded targets on one clock, (Nc,), (Nc,14) deg, (Nc,2) mm.
        images: camera name -> :class:`ImageStream`.
        cameras: camera name -> :class:`CameraCalibration`.
        T_body_base: (2,4,4) left, right arm base in the body frame, metres.
        T_flange_tcp: (4,4) tool transform, metres.
    """

    task: str
    task_name: str
    scene: str
    operator: str
    session: str
    success: bool
    fps: float
    kinematics_config: str
    kinematics_config_sha256: str
    arms_t: np.ndarray
    qpos: np.ndarray
    grippers_t: np.ndarray
    width: np.ndarray
    cmd_t: np.ndarray
    qpos_cmd: np.ndarray
    width_cmd: np.ndarray
    images: dict[str, ImageStream]
    cameras: dict[str, CameraCalibration]
    T_body_base: np.ndarray
    T_flange_tcp: np.ndarray
    robot_config: str = ROBOT_CONFIG
    extra_attrs: dict[str, str] = field(default_factory=dict)

    def validate(self) -> None:
        """Check shapes, dtypes, monotonic clocks and camera sets; raise :class:`MarvinFormatError`."""
        _check_stream("observations/arms", self.arms_t, self.qpos, 14)
        _check_stream("observations/grippers", self.grippers_t, self.width, 2)
        _check_stream("actions/arms", self.cmd_t, self.qpos_cmd, 14)
        _check_stream("actions/grippers", self.cmd_t, self.width_cmd, 2)
        if set(self.images) != set(CAMERAS) or set(self.cameras) != set(CAMERAS):
            raise MarvinFormatError("bad_shape", f"cameras must be {CAMERAS}; got images {sorted(self.images)}, "
                                                 f"calibrations {sorted(self.cameras)}")
        for cam, s in self.images.items():
            _check_clock(f"images/{cam}", s.timestamp_ns)
            if len(s.jpeg) != len(s.timestamp_ns):
                raise MarvinFormatError("stream_length_mismatch",
                                        f"images/{cam}: {len(s.jpeg)} frames for {len(s.timestamp_ns)} timestamps")
        for cam, c in self.cameras.items():
            if c.model not in CAMERA_MODELS:
                raise MarvinFormatError("bad_shape", f"cameras/{cam}: unknown model {c.model!r}")
            if np.shape(c.K) != (3, 3) or np.shape(c.dist) != (4,) or np.shape(c.T_mount_cam) != (4, 4):
                raise MarvinFormatError("bad_shape", f"cameras/{cam}: K (3,3), dist (4,), T (4,4) expected")
        if np.shape(self.T_body_base) != (2, 4, 4) or np.shape(self.T_flange_tcp) != (4, 4):
            raise MarvinFormatError("bad_shape", "robot/T_body_base must be (2,4,4) and robot/T_flange_tcp (4,4)")


def _check_clock(name: str, t: np.ndarray) -> None:
    t = np.asarray(t)
    if t.ndim != 1 or t.dtype != np.int64:
        raise MarvinFormatError("bad_shape", f"{name}/timestamp_ns must be 1-D int64, got {t.dtype} {t.shape}")
    if len(t) and np.any(np.diff(t) <= 0):
        raise MarvinFormatError("non_monotonic_timestamps", f"{name}/timestamp_ns is not strictly increasing")


def _check_stream(name: str, t: np.ndarray, x: np.ndarray, dim: int) -> None:
    _check_clock(name, t)
    x = np.asarray(x)
    if x.shape != (len(t), dim) or x.dtype != np.float64:
        raise MarvinFormatError("bad_shape", f"{name}: expected float64 ({len(t)}, {dim}), got {x.dtype} {x.shape}")
    if not np.isfinite(x).all():
        raise MarvinFormatError("nan_pose", f"{name}: non-finite values")


def measured_rate_hz(timestamp_ns: np.ndarray) -> float:
    """A stream's rate from its timestamps: 1 / the median interval (robust to dropped frames and jitter).

    NaN for fewer than two timestamps.
    """
    t = np.asarray(timestamp_ns, dtype=np.int64)
    if len(t) < 2:
        return float("nan")
    return 1e9 / float(np.median(np.diff(t)))


def write_marvin_episode(path: str | Path, ep: MarvinEpisode) -> None:
    """Validate ``ep`` and write it atomically to ``path`` (``episode_<NNNNNN>.hdf5``)."""
    import h5py

    ep.validate()
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs.update({
            "format": FORMAT, "schema_version": SCHEMA_VERSION, "task": ep.task, "task_name": ep.task_name,
            "scene": ep.scene, "operator": ep.operator, "session": ep.session, "success": bool(ep.success),
            "robot_config": ep.robot_config, "kinematics_config": ep.kinematics_config,
            "kinematics_config_sha256": ep.kinematics_config_sha256, "joint_unit": "deg", "length_unit": "mm",
            "fps": float(ep.fps), **ep.extra_attrs,
        })
        g = f.create_group("observations/arms")
        g["timestamp_ns"], g["qpos"] = ep.arms_t, ep.qpos
        g = f.create_group("observations/grippers")
        g["timestamp_ns"], g["width"] = ep.grippers_t, ep.width
        g = f.create_group("actions/arms")
        g["timestamp_ns"], g["qpos_cmd"] = ep.cmd_t, ep.qpos_cmd
        g = f.create_group("actions/grippers")
        g["timestamp_ns"], g["width_cmd"] = ep.cmd_t, ep.width_cmd
        for cam in CAMERAS:
            s = ep.images[cam]
            g = f.create_group(f"images/{cam}")
            g.attrs["width"], g.attrs["height"] = int(s.width), int(s.height)
            g["timestamp_ns"] = s.timestamp_ns
            ds = g.create_dataset("jpeg", (len(s.jpeg),), dtype=h5py.vlen_dtype(np.uint8))
            for i, buf in enumerate(s.jpeg):
                ds[i] = np.asarray(buf, dtype=np.uint8)
            c = ep.cameras[cam]
            cg = f.create_group(f"cameras/{cam}")
            cg.attrs["model"] = c.model
            cg["K"], cg["dist"] = np.asarray(c.K, np.float64), np.asarray(c.dist, np.float64)
            cg["T_flange_cam" if c.mount == "flange" else "T_body_cam"] = np.asarray(c.T_mount_cam, np.float64)
        f["robot/T_body_base"] = np.asarray(ep.T_body_base, np.float64)
        f["robot/T_flange_tcp"] = np.asarray(ep.T_flange_tcp, np.float64)
        for name in ("T_body_base", "T_flange_tcp"):
            f[f"robot/{name}"].attrs["unit"] = "m"


def read_marvin_episode(path: str | Path) -> MarvinEpisode:
    """Read and validate one episode file.

    Raises:
        MarvinFormatError: not HDF5, wrong ``@format``/``@schema_version``, or a missing or
            malformed key (the message names it, ``reason`` the rejection it maps to).
    """
    import h5py

    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise MarvinFormatError("truncated_hdf5", f"{path}: not a readable HDF5 file ({e})") from None
    with f:
        def get(key: str) -> np.ndarray:
            if key not in f:
                raise MarvinFormatError("missing_key", f"{path}: missing dataset {key!r}")
            return f[key][()]

        def attr(obj, key: str):
            if key not in obj.attrs:
                raise MarvinFormatError("missing_key", f"{path}: missing attribute {obj.name}@{key}")
            v = obj.attrs[key]
            return v.decode() if isinstance(v, bytes) else v

        if attr(f, "format") != FORMAT:
            raise MarvinFormatError("bad_shape", f"{path}: @format is {attr(f, 'format')!r}, expected {FORMAT!r}")
        if int(attr(f, "schema_version")) != SCHEMA_VERSION:
            raise MarvinFormatError("bad_shape", f"{path}: unsupported schema_version {attr(f, 'schema_version')}")
        images, cameras = {}, {}
        for cam in CAMERAS:
            if f"images/{cam}" not in f:
                raise MarvinFormatError("missing_key", f"{path}: missing group 'images/{cam}'")
            g = f[f"images/{cam}"]
            images[cam] = ImageStream(get(f"images/{cam}/timestamp_ns"), list(get(f"images/{cam}/jpeg")),
                                      int(attr(g, "width")), int(attr(g, "height")))
            if f"cameras/{cam}" not in f:
                raise MarvinFormatError("missing_key", f"{path}: missing group 'cameras/{cam}'")
            model = attr(f[f"cameras/{cam}"], "model")
            mount = "T_flange_cam" if model == "fisheye_kb4" else "T_body_cam"
            cameras[cam] = CameraCalibration(get(f"cameras/{cam}/K"), get(f"cameras/{cam}/dist"), model,
                                             get(f"cameras/{cam}/{mount}"))
        known = {"format", "schema_version", "task", "task_name", "scene", "operator", "session", "success",
                 "robot_config", "kinematics_config", "kinematics_config_sha256", "joint_unit", "length_unit", "fps"}
        if attr(f, "joint_unit") != "deg" or attr(f, "length_unit") != "mm":
            raise MarvinFormatError("bad_shape", f"{path}: units must be deg / mm")
        ep = MarvinEpisode(
            task=attr(f, "task"), task_name=attr(f, "task_name"), scene=attr(f, "scene"),
            operator=attr(f, "operator"), session=attr(f, "session"), success=bool(attr(f, "success")),
            fps=float(attr(f, "fps")), kinematics_config=attr(f, "kinematics_config"),
            kinematics_config_sha256=attr(f, "kinematics_config_sha256"),
            arms_t=get("observations/arms/timestamp_ns"), qpos=get("observations/arms/qpos"),
            grippers_t=get("observations/grippers/timestamp_ns"), width=get("observations/grippers/width"),
            cmd_t=get("actions/arms/timestamp_ns"), qpos_cmd=get("actions/arms/qpos_cmd"),
            width_cmd=get("actions/grippers/width_cmd"), images=images, cameras=cameras,
            T_body_base=get("robot/T_body_base"), T_flange_tcp=get("robot/T_flange_tcp"),
            robot_config=attr(f, "robot_config"),
            extra_attrs={k: str(attr(f, k)) for k in f.attrs if k not in known},
        )
        if not np.array_equal(get("actions/grippers/timestamp_ns"), ep.cmd_t):
            raise MarvinFormatError("stream_length_mismatch",
                                    f"{path}: actions/arms and actions/grippers must share one clock")
    ep.validate()
    return ep
