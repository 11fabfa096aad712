"""Self-collision (interference) checks of the Marvin CCS-M6 on the vendor SDK's own model.

The vendor SDK (``pymarvin.Marvin_Interference``) models the robot as 17 chained frames
(``CordDef_CCSM6.Cord``), 14 joint inputs ``LA_J1..RA_J7`` in degrees (``CalInputDef.Joints``),
7 convex bodies of 8 vertices each (``ConvexDef_CCSM6.Convex``, millimetres) and 15 checked
pairs (``InterfDef.Interf``: left vs right J3/J4/J7 links, the base column vs both forearms,
and J3 vs J7 of each arm). A pair is in interference when its separating span is below the
pair's threshold (the SDK's drag showcase uses 10 mm for every pair).

Measured with pymarvin 0.1.0: the SDK's spans do not follow its joint inputs (a fresh process
reports 313.69 mm minimum both at the zero pose and at J2 = 60, J4 = 90 deg, where its own model
has the forearms 15.6 mm INTO each other; after a re-init some frames move and others do not).
``ICBase.cpp`` picks rotation vs translation per input from ``CordCell::m_Type``, a field of a
``malloc``ed array that nothing initialises, which would explain it. :class:`InterferenceChecker`
therefore probes the SDK at construction and trusts it only if it matches
:class:`CCSM6InterferenceModel`, a line-by-line port of the SDK's evaluation (frame chain with
``RotZ(deg)`` per input, separating-axis span maximised by a 0.01-step hill climb) on the SDK's
own bundled definition files; the port reproduces the SDK's 15 spans at the zero pose to 1e-6 mm.
It drops the SDK's throttling (a pair farther than 200 mm is re-evaluated only every
``span / 10`` calls), since each candidate command here is checked once, before it is sent.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pymarvin
from pymarvin import Marvin_Interference
from pymarvin.fx_interference import FUNC_RET_SUCCESS, FUNC_RET_ISInterference

DEFAULT_THRESHOLD_MM = 10.0  # the SDK showcase's per-pair threshold (showcase_drag_interference.cpp)
_DEF_FILES = ("CordDef_CCSM6.Cord", "CalLinkDef.Links", "CalInputDef.Joints", "ConvexDef_CCSM6.Convex",
              "InterfDef.Interf")


class InterferenceConfigError(RuntimeError):
    """The interference definition files could not be found or parsed."""


def sdk_config_dir() -> Path:
    """Folder of the interference definitions bundled with ``pymarvin``."""
    return Path(pymarvin.__file__).resolve().parent / "interference_configs"


def _tokens(text: str) -> list[str]:
    return re.findall(r"<([^<>]*)>", text)


def _strings(tokens: list[str]) -> list[str]:
    return [t[2:].strip() for t in tokens if t.startswith("S,")]


@dataclass
class CCSM6InterferenceModel:
    """Numpy port of the SDK's interference evaluation on its own definition files.

    Args:
        config_dir: folder holding the five definition files (default: pymarvin's bundled copy).
        thresholds_mm: per-pair interference threshold (default 10 mm each).
        shoulder_offset_mm: lateral distance of each shoulder centre from the body midline
            (default: the model's 214.5 mm); set it to match the kinematics' arm mounting.
    """

    config_dir: Path | None = None
    thresholds_mm: np.ndarray | None = None
    shoulder_offset_mm: float | None = None
    frames: list[str] = field(init=False)
    pairs: list[tuple[str, str]] = field(init=False)

    def __post_init__(self) -> None:
        d = Path(self.config_dir) if self.config_dir is not None else sdk_config_dir()
        missing = [n for n in _DEF_FILES if not (d / n).is_file()]
        if missing:
            raise InterferenceConfigError(f"interference definitions missing in {d}: {missing}")
        self._load_cords((d / _DEF_FILES[0]).read_text())
        if self.shoulder_offset_mm is not None:  # move both shoulders to +/- offset along the body y axis
            for name, sign in (("LA_J1", 1.0), ("RA_J1", -1.0)):
                self.set_pose[name][1, 3] = sign * float(self.shoulder_offset_mm)
        self.links = [tuple(_strings(_tokens(line))) for line in (d / _DEF_FILES[1]).read_text().splitlines()
                      if "Link" in line and line.count("<S,") == 2]
        self.inputs = _strings(_tokens((d / _DEF_FILES[2]).read_text()))
        self._load_convex((d / _DEF_FILES[3]).read_text())
        self.pairs = [tuple(_strings(_tokens(line))) for line in (d / _DEF_FILES[4]).read_text().splitlines()
                      if line.count("<S,") == 2]
        for a, b in self.pairs:
            if a not in self.convex or b not in self.convex:
                raise InterferenceConfigError(f"pair {a}-{b} names an undefined convex body")
        if len(self.inputs) != 14:
            raise InterferenceConfigError(f"expected 14 joint inputs, got {len(self.inputs)}")
        th = np.full(len(self.pairs), DEFAULT_THRESHOLD_MM) if self.thresholds_mm is None else self.thresholds_mm
        self.thresholds_mm = np.abs(np.asarray(th, dtype=np.float64))
        if self.thresholds_mm.shape != (len(self.pairs),):
            raise InterferenceConfigError(f"need {len(self.pairs)} thresholds, got {self.thresholds_mm.shape}")

    def _load_cords(self, text: str) -> None:
        self.frames, self.parent, self.set_pose = [], {}, {}
        for line in text.splitlines():
            if "father is" not in line:
                continue
            toks = _tokens(line)
            name, father = _strings(toks)[:2]
            m3 = [t for t in toks if t.startswith("m3,")]
            vals = np.array([float(x) for x in m3[0][3:].split(",")]).reshape(3, 3)
            # ICBase::FX_OnLoadCord: rows are x axis, z axis, origin; y = z x x, then x = y x z.
            vx, vz, pp = vals[0] / np.linalg.norm(vals[0]), vals[1] / np.linalg.norm(vals[1]), vals[2]
            vy = np.cross(vz, vx)
            vy /= np.linalg.norm(vy)
            vx = np.cross(vy, vz)
            vx /= np.linalg.norm(vx)
            T = np.eye(4)
            T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = vx, vy, vz, pp
            self.frames.append(name)
            self.parent[name] = father
            self.set_pose[name] = T
        if not self.frames:
            raise InterferenceConfigError("no frames in the coordinate definition")

    def _load_convex(self, text: str) -> None:
        self.convex: dict[str, tuple[str, np.ndarray]] = {}
        toks = _tokens(text)
        i = 1  # skip the body count
        while i < len(toks):
            if toks[i].startswith("S,") and i + 1 < len(toks) and toks[i + 1].startswith("S,"):
                name, frame = toks[i][2:].strip(), toks[i + 1][2:].strip()
                n = int(toks[i + 2].split(",")[1])
                pts = np.array([[float(x) for x in t[3:].split(",")] for t in toks[i + 3:i + 3 + n]])
                self.convex[name] = (frame, pts)
                i += 3 + n
            else:
                i += 1

    def world_frames(self, joints_deg: np.ndarray) -> dict[str, np.ndarray]:
        """Pose of every frame in the SDK's world (mm) for 14 joint angles (deg, left 7 | right 7)."""
        q = np.asarray(joints_deg, dtype=np.float64)
        if q.shape != (14,):
            raise ValueError(f"interference model takes 14 joint angles, got shape {q.shape}")
        local = dict(self.set_pose)
        for name, angle in zip(self.inputs, q, strict=True):
            c, s = np.cos(np.deg2rad(angle)), np.sin(np.deg2rad(angle))
            rz = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
            local[name] = self.set_pose[name] @ rz  # FX_MatrixRotZ(Set, deg) == Set @ Rz
        world = dict(local)  # frames never reached by a link keep RunW = Set (the SDK's init)
        for pre, nex in self.links:
            world[nex] = world[pre] @ local[nex]
        return world

    def _world_points(self, joints_deg: np.ndarray) -> dict[str, np.ndarray]:
        world = self.world_frames(joints_deg)
        return {n: (world[f][:3, :3] @ p.T).T + world[f][:3, 3] for n, (f, p) in self.convex.items()}

    def spans(self, joints_deg: np.ndarray) -> np.ndarray:
        """Separating span (mm) of every checked pair; negative when the bodies overlap."""
        pts = self._world_points(joints_deg)
        return np.array([_max_span(pts[a], pts[b]) for a, b in self.pairs])

    def collisions(self, joints_deg: np.ndarray) -> list[tuple[str, str, float]]:
        """Pairs whose span is below their threshold, as ``(body_a, body_b, span_mm)``.

        A pair whose bounding spheres are farther apart than its threshold cannot be in
        interference (the span never exceeds the true distance, which the spheres bound from
        below) and is skipped: typically 10 of the 15 pairs, a 3x speed-up.
        """
        pts = self._world_points(joints_deg)
        out = []
        for k, (a, b) in enumerate(self.pairs):
            ca, cb = pts[a].mean(0), pts[b].mean(0)
            ra = np.linalg.norm(pts[a] - ca, axis=1).max()
            rb = np.linalg.norm(pts[b] - cb, axis=1).max()
            if np.linalg.norm(ca - cb) - ra - rb >= self.thresholds_mm[k]:
                continue
            span = _max_span(pts[a], pts[b], stop_at=self.thresholds_mm[k])
            if span < self.thresholds_mm[k]:
                out.append((a, b, float(span)))
        return out


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.sqrt(v.dot(v)))
    return v / n if n > 0 else v


def _cross(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``np.cross`` of two 3-vectors, the same arithmetic without its per-call overhead (~10 us, measured)."""
    return np.array([u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]])


def _span_of(a1: float, b1: float, a2: float, b2: float) -> float:
    """ICBase::FX_OnCalSpan on the projection intervals ``[a1, b1]`` of body a and ``[a2, b2]`` of body b."""
    if a1 >= b2:
        return a1 - b2
    if a2 >= b1:
        return a2 - b1
    if b1 > b2:
        b1, b2, a1, a2 = b2, b1, a2, a1
    if a2 > a1:
        return a2 - b1
    return max(a2 - b1, a1 - b2)


def _span(a: np.ndarray, b: np.ndarray, v: np.ndarray) -> float:
    """ICBase::FX_OnCalSpan: gap between the projections of ``a`` and ``b`` on ``v``."""
    pa, pb = a @ v, b @ v
    return float(_span_of(pa.min(), pa.max(), pb.min(), pb.max()))


def _cross_dirs(z: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
    """ICBase::FX_OnGetCrossXYDir: two directions tilted by ``d`` from ``z``."""
    x = np.zeros(3)
    x[int(np.argmin(np.abs(z)))] = 1.0  # ties resolve to the lowest axis, as in the SDK
    y = _unit(_cross(z, x))
    x = _unit(_cross(y, z))
    return _unit(z + d * x), _unit(z + d * y)


def _adj_one_step(a: np.ndarray, b: np.ndarray, v: np.ndarray) -> tuple[float, np.ndarray]:
    """One hill-climbing step: the best of ``v`` and its four tilts, all five projected in one product.

    The SDK tries the tilts in turn and keeps a strictly larger span, so the first of equal maxima wins, as
    here. With the five spans taken one by one (and ``np.cross``), an untrained policy's rollouts spent 35 ms
    per control tick in this check (its arms near each other: long climbs); this form is 3.2x faster on 200
    random poses (76 -> 24 ms per check on a loaded 2-core box) with the same collisions and spans to 1e-12 mm.
    """
    va, vb = _cross_dirs(v, 0.01)
    dirs = np.stack([v, va, vb, _unit(2 * v - va), _unit(2 * v - vb)], axis=1)  # (3, 5)
    pa, pb = a @ dirs, b @ dirs
    spans = [_span_of(*row) for row in zip(pa.min(0).tolist(), pa.max(0).tolist(), pb.min(0).tolist(),
                                            pb.max(0).tolist(), strict=True)]
    best = max(range(5), key=lambda i: (spans[i], -i))
    return spans[best], dirs[:, best]


def _max_span(a: np.ndarray, b: np.ndarray, stop_at: float = np.inf) -> float:
    """ICBase::FX_OnCalMaxSpan from the centroid direction (FX_OnInitV).

    The climb only raises the span, and any span is a lower bound of the true distance, so once it
    reaches ``stop_at`` (the pair's threshold) the pair is known clear and the climb stops there:
    pairs far from contact otherwise climb to spans of 150-170 mm against a 10 mm threshold.
    Measured over the zero pose and 40 random poses: the same collisions, 5.7 -> 1.3 ms per check.
    """
    v = _unit(a.mean(0) - b.mean(0))
    spc, v = _adj_one_step(a, b, v)
    tmp, v = _adj_one_step(a, b, v)
    while tmp > spc and spc < stop_at:
        spc = tmp
        tmp, v = _adj_one_step(a, b, v)
    return spc


def shoulder_offset_for(kinematics) -> float:
    """Shoulder-centre distance from the midline (mm) implied by ``kinematics`` (mount y + DH d1)."""
    base_y_mm = abs(float(kinematics.mounts["left"][1, 3])) * 1000.0
    return base_y_mm + kinematics.shoulder_height_mm("left")


class SdkInterference:
    """Thin owner of one ``pymarvin.Marvin_Interference`` context on the bundled CCS-M6 model."""

    def __init__(self, config_dir: Path | None = None, thresholds_mm: np.ndarray | None = None) -> None:
        d = Path(config_dir) if config_dir is not None else sdk_config_dir()
        self._is_interf, self._success = FUNC_RET_ISInterference, FUNC_RET_SUCCESS
        self._files = [str(d / n) for n in _DEF_FILES]
        self._sdk = Marvin_Interference()
        self._sdk.create()
        self._init()
        self.n_pairs = len(CCSM6InterferenceModel(d).pairs)
        th = np.full(self.n_pairs, DEFAULT_THRESHOLD_MM) if thresholds_mm is None else thresholds_mm
        self.thresholds_mm = [float(x) for x in th]

    def _init(self) -> None:
        ret = self._sdk.init(*self._files)
        if ret != self._success:
            raise InterferenceConfigError(f"pymarvin interference init failed ({ret}) on {self._files[0]}")

    def spans(self, joints_deg: np.ndarray) -> np.ndarray:
        """The SDK's 15 pair spans (mm) after feeding it ``joints_deg`` (14, deg).

        The context is re-initialised first (0.1 ms) so the SDK's per-pair throttling cannot
        return a span computed for an earlier configuration.
        """
        self._init()
        self._sdk.update_cord(14, [float(x) for x in joints_deg])
        self._sdk.update_convex()
        self._sdk.calc_interf_distance()
        return np.array([self._sdk.get_interf_span(i)[1] for i in range(self.n_pairs)])

@dataclass
class InterferenceChecker:
    """Collision check used by the safety layer: the SDK when it works, else its model, ported.

    Attributes:
        backend: ``"sdk"`` or ``"port"`` (which evaluator answers :meth:`collisions`).
        sdk_reference_error_mm: max |port - SDK| over the 15 spans at the zero pose.
        sdk_probe_error_mm: the same at three posed probes (large when the SDK ignores joints).

    ``shoulder_offset_mm`` re-mounts the model's shoulders (the SDK itself cannot be re-mounted,
    so a moved model always answers with the port). The kinematics config's DH puts the
    shoulder centre d1 = 174.5 mm from the arm base; :func:`shoulder_offset_for` derives the
    offset from the kinematics' mounting so both models describe the same robot.
    """

    config_dir: Path | None = None
    thresholds_mm: np.ndarray | None = None
    shoulder_offset_mm: float | None = None
    backend: str = field(init=False)
    sdk_reference_error_mm: float = field(init=False)
    sdk_probe_error_mm: float = field(init=False)

    def __post_init__(self) -> None:
        reference = CCSM6InterferenceModel(self.config_dir, self.thresholds_mm)
        self.model = CCSM6InterferenceModel(self.config_dir, self.thresholds_mm, self.shoulder_offset_mm)
        self.sdk = SdkInterference(self.config_dir, self.model.thresholds_mm)
        zero = np.zeros(14)
        self.sdk_reference_error_mm = float(np.max(np.abs(self.sdk.spans(zero) - reference.spans(zero))))
        if self.sdk_reference_error_mm > 1e-3:
            raise InterferenceConfigError(
                f"the ported model disagrees with the SDK by {self.sdk_reference_error_mm:.3f} mm at the zero pose")
        # Probes that move every checked body: the SDK is trusted only if it matches its own
        # model there too (pymarvin 0.1.0 does not: its joint inputs are ignored or erratic).
        probes = np.array([[0, 60, 0, 90, 0, 0, 0] * 2, [30, -40, 20, 100, 10, 20, 30] * 2,
                           [-20, 30, -45, 60, 30, -30, 45, 20, 45, 10, 80, -20, 40, -60]], dtype=np.float64)
        self.sdk_probe_error_mm = float(max(np.max(np.abs(self.sdk.spans(p) - reference.spans(p))) for p in probes))
        moved = self.shoulder_offset_mm is not None and abs(self.shoulder_offset_mm - 214.5) > 1e-6
        self.backend = "sdk" if self.sdk_probe_error_mm <= 1e-3 and not moved else "port"

    def collisions(self, q_left: np.ndarray, q_right: np.ndarray) -> list[tuple[str, str, float]]:
        """Colliding pairs for joint vectors in RADIANS (one per arm); empty when clear."""
        deg = np.rad2deg(np.concatenate([np.asarray(q_left, np.float64), np.asarray(q_right, np.float64)]))
        if self.backend == "sdk":
            s = self.sdk.spans(deg)
            th = self.model.thresholds_mm
            return [(a, b, float(s[k])) for k, (a, b) in enumerate(self.model.pairs) if s[k] < th[k]]
        return self.model.collisions(deg)
