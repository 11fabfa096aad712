"""A tiny polygon soup and painter's-algorithm rasteriser on OpenCV.

Every primitive is a set of convex planar faces with an outward normal; the rasteriser sorts
the faces of all primitives far to near and fills them with ``cv2.fillConvexPoly`` (Lambert
shading, back faces culled). Spheres are drawn as shaded discs in the same depth order.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

MAX_FACE_VERTS = 16
LAYER_FLOOR, LAYER_TABLE, LAYER_DECAL, LAYER_OBJECTS = 0, 1, 2, 3
LIGHT_DIR = np.array([-0.35, 0.25, 0.9]) / np.linalg.norm([-0.35, 0.25, 0.9])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product (np.cross is ~10x slower on small arrays)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], 1)


def _perp(d: np.ndarray) -> np.ndarray:
    a = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    p = _cross(d[None], a[None])[0]
    return p / np.linalg.norm(p)


_BOX_FACES = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
_BOX_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])


@dataclass
class Mesh:
    """A growing soup of faces in one frame (the table frame for the world)."""

    verts: list[np.ndarray] = field(default_factory=list)
    faces: list[list[int]] = field(default_factory=list)
    normals: list[np.ndarray] = field(default_factory=list)
    colors: list[tuple[float, float, float]] = field(default_factory=list)
    two_sided: list[bool] = field(default_factory=list)
    groups: list[int] = field(default_factory=list)
    layers: list[int] = field(default_factory=list)
    spheres: list[tuple[np.ndarray, float, tuple[float, float, float]]] = field(default_factory=list)
    _n: int = 0

    def copy(self) -> Mesh:
        """A copy that can grow without touching this mesh (static scene parts are built once)."""
        return Mesh(list(self.verts), list(self.faces), list(self.normals), list(self.colors), list(self.two_sided),
                    list(self.groups), list(self.layers), list(self.spheres), self._n)

    def add_faces(self, V: np.ndarray, faces: list[list[int]], color, *, centre: np.ndarray | None = None,
                  two_sided: bool = False, group: int = 0, layer: int = LAYER_OBJECTS) -> None:
        """Add faces over vertices ``V`` (k,3); normals point away from ``centre`` (default: the centroid).

        ``layer`` orders drawing before depth: the floor and table top are painted first, then
        flat decals on the table, then everything else far to near (painter's algorithm).
        """
        V = np.asarray(V, float)
        c = V.mean(0) if centre is None else np.asarray(centre, float)
        idx = np.array([f[:3] for f in faces])
        p0, p1, p2 = V[idx[:, 0]], V[idx[:, 1]], V[idx[:, 2]]
        n = _cross(p1 - p0, p2 - p0)
        nn = np.sqrt((n * n).sum(1, keepdims=True))
        n = np.where(nn > 1e-12, n / np.maximum(nn, 1e-12), [0.0, 0.0, 1.0])
        if len({len(f) for f in faces}) == 1:
            centroids = V[np.array(faces)].mean(1)
        else:
            centroids = np.array([V[f].mean(0) for f in faces])
        n *= np.where(((centroids - c) * n).sum(1, keepdims=True) < 0, -1.0, 1.0)
        base = self._n
        self.faces.extend([i + base for i in f] for f in faces)
        self.normals.extend(n)
        k = len(faces)
        self.colors.extend([tuple(color)] * k)
        self.two_sided.extend([two_sided] * k)
        self.groups.extend([group] * k)
        self.layers.extend([layer] * k)
        self.verts.append(V)
        self._n += len(V)

    def box(self, T: np.ndarray, size, color, *, group: int = 0, layer: int = LAYER_OBJECTS) -> None:
        """A box of ``size`` (sx,sy,sz) centred at pose ``T``."""
        V = (_BOX_CORNERS * np.asarray(size)) @ T[:3, :3].T + T[:3, 3]
        self.add_faces(V, _BOX_FACES, color, centre=T[:3, 3], group=group, layer=layer)

    def segment(self, p0: np.ndarray, p1: np.ndarray, thickness: float, color, *, up: np.ndarray | None = None,
                width: float | None = None) -> None:
        """A square-section bar from ``p0`` to ``p1`` (fingers, forearms, robot links)."""
        d = np.asarray(p1, float) - p0
        L = np.linalg.norm(d)
        if L < 1e-6:
            return
        z = d / L
        x = _perp(z) if up is None else _cross(_cross(z[None], np.asarray(up, float)[None]), z[None])[0]
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, _cross(z[None], x[None])[0], z], 1)
        T[:3, 3] = (np.asarray(p0) + p1) / 2
        self.box(T, (thickness, thickness if width is None else width, L), color)

    def cylinder(self, T: np.ndarray, radius: float, height: float, color, *, top_color=None, n: int = 12,
                 group: int = 0, layer: int = LAYER_OBJECTS) -> None:
        """A vertical (local z) cylinder standing on the local origin."""
        a = np.linspace(0, 2 * np.pi, n, endpoint=False)
        ring = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(n)], 1)
        V = np.concatenate([ring, ring + [0, 0, height]]) @ T[:3, :3].T + T[:3, 3]
        centre = T[:3, 3] + T[:3, 2] * height / 2
        sides = [[i, (i + 1) % n, n + (i + 1) % n, n + i] for i in range(n)]
        self.add_faces(V, sides, color, centre=centre, group=group, layer=layer)
        self.add_faces(V, [list(range(n))], color, centre=centre, group=group, layer=layer)
        self.add_faces(V, [list(range(n, 2 * n))], color if top_color is None else top_color, centre=centre,
                       group=group, layer=layer)

    def quad(self, corners: np.ndarray, color, *, two_sided: bool = True, layer: int = LAYER_OBJECTS) -> None:
        """A planar convex quad (table tiles, cloth, screens)."""
        self.add_faces(np.asarray(corners, float), [[0, 1, 2, 3]], color, two_sided=two_sided, layer=layer)

    def sphere(self, centre: np.ndarray, radius: float, color) -> None:
        """A ball, drawn as a shaded disc."""
        self.spheres.append((np.asarray(centre, float), float(radius), tuple(color)))

    def arrays(self):
        """Packed ``(V, faces (F,M) padded, counts, normals, colors, two_sided, groups, layers, centroids)``.

        ``centroids`` (F,3) are the means of the padded faces' vertices: view-independent, so they
        are computed here once for all the views that share this packing.
        """
        V = np.concatenate(self.verts) if self.verts else np.zeros((0, 3))
        F = np.array([f + [f[-1]] * (MAX_FACE_VERTS - len(f)) for f in self.faces], dtype=np.int64).reshape(
            -1, MAX_FACE_VERTS)
        counts = np.array([len(f) for f in self.faces], dtype=np.int64)
        return (V, F, counts, np.array(self.normals).reshape(-1, 3), np.array(self.colors).reshape(-1, 3),
                np.array(self.two_sided, dtype=bool), np.array(self.groups, dtype=np.int64),
                np.array(self.layers, dtype=np.int64), V[F].mean(1))


def rasterize(mesh: Mesh, camera, T_frame_cam: np.ndarray, background=(0.8, 0.82, 0.86),
              exclude_group: int = -1, packed: tuple | None = None) -> np.ndarray:
    """Render ``mesh`` (in the frame of ``T_frame_cam``) through ``camera``; RGB uint8 (H,W,3).

    Args:
        mesh: the faces and spheres to draw.
        camera: a :class:`~umibridge.synth.camera.PinholeCamera` or ``FisheyeCamera``.
        T_frame_cam: camera-to-frame pose (OpenCV axes).
        background: RGB in [0,1] behind everything.
        exclude_group: faces of this group are skipped (a wrist camera's own housing).
        packed: ``mesh.arrays()`` when several views share one mesh.
    """
    img = np.empty((camera.height, camera.width, 3), np.uint8)
    img[:] = np.round(np.asarray(background) * 255).astype(np.uint8)
    V, F, counts, N, C, two, groups, layers, centroid = mesh.arrays() if packed is None else packed
    R, t = T_frame_cam[:3, :3], T_frame_cam[:3, 3]
    ops: list[tuple[int, float, int, object]] = []
    if len(F):
        Pc = (V - t) @ R
        uv, valid = camera.project(Pc)
        fv = F
        ok = valid[fv].all(1) & (groups != exclude_group)
        facing = np.einsum("fk,fk->f", N, centroid - t)
        ok &= two | (facing < 0)
        depth = np.linalg.norm(Pc[fv].mean(1), axis=1)
        lam = np.abs(N @ LIGHT_DIR)
        shade = np.clip(0.45 + 0.6 * lam, 0, 1.15)[:, None] * C
        cols = np.clip(shade * 255, 0, 255).tolist()
        pts = np.round(uv * 16).astype(np.int64)
        fp = pts[fv]  # (F, M, 2) in 1/16 px
        fpt = np.ascontiguousarray(fp.transpose(0, 2, 1))  # (F, 2, M): ~5x faster min/max than over axis 1
        lo, hi = fpt.min(2), fpt.max(2)
        w16, h16 = camera.width * 16, camera.height * 16
        ok &= (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] < w16) & (lo[:, 1] < h16)  # on screen
        ok &= np.abs(fp).max((1, 2)) < (1 << 20)  # OpenCV's fixed-point limit
        fp32 = fp.astype(np.int32)
        for i in np.nonzero(ok)[0].tolist():
            ops.append((int(layers[i]), float(depth[i]), 0, (fp32[i, : counts[i]], cols[i])))
    for centre, radius, color in mesh.spheres:
        Pc = (centre - t) @ R
        uv, valid = camera.project(np.stack([Pc, Pc + np.array([radius, 0.0, 0.0])]))  # radius along image x
        if not valid.all():
            continue
        r = float(np.linalg.norm(uv[1] - uv[0]))
        ops.append((LAYER_OBJECTS, float(np.linalg.norm(Pc)), 1, (uv[0], r, color)))
    ops.sort(key=lambda o: (o[0], -o[1]))
    for _, _, kind, data in ops:
        if kind == 0:
            p, col = data
            cv2.fillConvexPoly(img, p, col, lineType=cv2.LINE_AA, shift=4)
        else:
            c, r, color = data
            if r < 0.5 or r > 4 * max(camera.width, camera.height):
                continue
            base = np.asarray(color) * 255
            ctr = (int(round(c[0] * 16)), int(round(c[1] * 16)))
            cv2.circle(img, ctr, int(round(r * 16)), tuple(float(x) for x in base * 0.7), -1, cv2.LINE_AA, 4)
            hl = (int(round((c[0] - 0.25 * r) * 16)), int(round((c[1] - 0.25 * r) * 16)))
            cv2.circle(img, hl, int(round(r * 0.6 * 16)), tuple(float(x) for x in np.minimum(base * 1.05, 255)),
                       -1, cv2.LINE_AA, 4)
    return img
