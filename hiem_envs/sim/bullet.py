"""A scene spec built into its own pybullet client, and the off-screen camera.

Parts are merged into one pybullet body per (label, colour), so a whole apartment is a few
dozen bodies: TinyRenderer's cost grows with the number of bodies, and segmentation only
needs body ids to recover labels. A body holds at most as many parts as pybullet keeps per
``createVisualShapeArray`` (:func:`max_shapes_per_array`); larger groups are split.
"""

from __future__ import annotations

import functools
import importlib.util
import math
import weakref
from collections import defaultdict
from dataclasses import dataclass

import numpy as np
import pybullet as p

from hiem_envs.scenes.catalogue import LABEL_IDS
from hiem_envs.scenes.models import Part
from hiem_envs.scenes.spec import SceneSpec

RENDERERS = ("tiny", "egl")
_SHAPES = {"box": p.GEOM_BOX, "cylinder": p.GEOM_CYLINDER, "sphere": p.GEOM_SPHERE}
_PROBE_SHAPES = 64
_EYE_NUDGE = 0.00731
_CULL_MARGIN = math.radians(3.0)


@dataclass(frozen=True)
class Camera:
    """The robot's camera.

    :param resolution: width and height of the images in pixels
    :param fov: vertical (and horizontal) field of view in degrees
    :param height: height of the camera above the floor in metres
    :param max_depth: far plane in metres; depth is clipped to it
    :param near: near plane in metres
    """

    resolution: int = 64
    fov: float = 60.0
    height: float = 0.6
    max_depth: float = 10.0
    near: float = 0.05


@functools.cache
def max_shapes_per_array() -> int:
    """The most visual shapes one ``createVisualShapeArray`` call keeps, measured once per process.

    pybullet copies the array into a fixed-size command (``MAX_COMPOUND_COLLISION_SHAPES``, 16 in
    pybullet 3.2.x) and drops the rest without a word, so a body merged from more parts would lose
    walls and furniture. This builds one array of ``_PROBE_SHAPES`` boxes in a scratch client and
    counts what came back, so a pybullet with another limit is chunked at its own.
    """
    client = p.connect(p.DIRECT)
    try:
        n = _PROBE_SHAPES
        shape = p.createVisualShapeArray(
            shapeTypes=[p.GEOM_BOX] * n,
            halfExtents=[[0.05, 0.05, 0.05]] * n,
            visualFramePositions=[[0.2 * i, 0.0, 0.0] for i in range(n)],
            physicsClientId=client,
        )
        body = p.createMultiBody(baseMass=0, baseVisualShapeIndex=shape, physicsClientId=client)
        kept = len(p.getVisualShapeData(body, physicsClientId=client))
    finally:
        p.disconnect(physicsClientId=client)
    if kept < 1:
        raise RuntimeError("pybullet kept no visual shape of a createVisualShapeArray call")
    return kept


def _disconnect(client: int) -> None:
    try:
        p.disconnect(physicsClientId=client)
    except p.error:  # already gone
        pass


class BulletScene:
    """A scene in a private ``pybullet.DIRECT`` client.

    The client is released by :meth:`close` or, if the owner forgets, when this object is
    garbage-collected (``weakref.finalize``), so forgotten envs do not leak simulations.

    :param spec: the scene
    :param camera: camera settings
    :param renderer: ``"tiny"`` (TinyRenderer, CPU) or ``"egl"`` (EGL plugin, needs a GPU to be fast)
    :param cull: hide bodies outside the field of view before each render (TinyRenderer pays per body drawn)
    """

    def __init__(self, spec: SceneSpec, camera: Camera, renderer: str = "tiny", cull: bool = True) -> None:
        if renderer not in RENDERERS:
            raise ValueError(f"unknown renderer {renderer!r}; valid renderers: {', '.join(RENDERERS)}")
        self.camera = camera
        self.cull = cull
        self.client = p.connect(p.DIRECT)
        self._finalizer = weakref.finalize(self, _disconnect, self.client)
        try:
            self._renderer = self._setup_renderer(renderer)
            self.body_labels = self._build(spec)
        except Exception:
            self.close()
            raise
        self._proj = p.computeProjectionMatrixFOV(
            camera.fov, 1.0, camera.near, camera.max_depth, physicsClientId=self.client
        )

    def _setup_renderer(self, renderer: str) -> int:
        if renderer == "tiny":
            return p.ER_TINY_RENDERER
        spec = importlib.util.find_spec("eglRenderer")
        if spec is None or spec.origin is None:
            raise RuntimeError("renderer='egl' needs pybullet's eglRenderer plugin, which this pybullet lacks")
        if p.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=self.client) < 0:
            raise RuntimeError("renderer='egl': the EGL plugin failed to load (no EGL device?)")
        return p.ER_BULLET_HARDWARE_OPENGL

    def _build(self, spec: SceneSpec) -> np.ndarray:
        groups: dict[tuple[str, tuple[float, ...]], list[Part]] = defaultdict(list)
        for obj in spec.objects:
            for part in obj.parts:
                groups[(obj.label, part.color)].append(part)
        labels: dict[int, int] = {}
        boxes, colors = [], []
        per_body = max_shapes_per_array()
        for (label, color), parts in groups.items():
            for start in range(0, len(parts), per_body):
                chunk = parts[start : start + per_body]
                body = self._body(chunk, color)
                labels[body] = LABEL_IDS[label]
                ext = np.array([(q.pos[0], q.pos[1], *q.half_extents()[:2]) for q in chunk])
                boxes.append((*(ext[:, :2] - ext[:, 2:]).min(axis=0), *(ext[:, :2] + ext[:, 2:]).max(axis=0)))
                colors.append(color)
        # footprints (x0, y0, x1, y1) of the bodies, in body-id order, for culling
        order = sorted(labels)
        self._boxes = np.asarray([boxes[order.index(b)] for b in order], dtype=np.float64)
        self._colors = [colors[order.index(b)] for b in order]
        self._bodies = order
        self._shown = np.ones(len(order), dtype=bool)
        # segmentation holds body ids, -1 for background: index lut[body + 1]
        lut = np.zeros(max(labels) + 2, dtype=np.uint8)
        for body, lab in labels.items():
            lut[body + 1] = lab
        return lut

    def _body(self, parts: list[Part], color: tuple[float, ...]) -> int:
        kw: dict[str, list] = {
            "shapeTypes": [],
            "halfExtents": [],
            "radii": [],
            "lengths": [],
            "visualFramePositions": [],
        }
        for part in parts:
            kw["shapeTypes"].append(_SHAPES[part.shape])
            kw["halfExtents"].append(list(part.size) if part.shape == "box" else [0.0, 0.0, 0.0])
            kw["radii"].append(part.size[0] if part.shape != "box" else 0.0)
            kw["lengths"].append(part.size[1] if part.shape == "cylinder" else 0.0)
            kw["visualFramePositions"].append(list(part.pos))
        shape = p.createVisualShapeArray(physicsClientId=self.client, **kw)
        body = p.createMultiBody(baseMass=0, baseVisualShapeIndex=shape, physicsClientId=self.client)
        kept = len(p.getVisualShapeData(body, physicsClientId=self.client))
        if kept != len(parts):  # pybullet truncates silently; a missing wall must not pass unseen
            raise RuntimeError(f"pybullet kept {kept} of the {len(parts)} visual shapes of one body")
        p.changeVisualShape(body, -1, rgbaColor=[*color, 1.0], physicsClientId=self.client)
        return body

    def render(
        self, x: float, y: float, yaw: float, visible: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8, labels (H, W) uint8 and metric depth (H, W) float32 of one view.

        :param x: camera x in metres
        :param y: camera y in metres
        :param yaw: heading in radians
        :param visible: bodies to draw, as from :meth:`in_view` (default: computed here when culling)
        """
        cam = self.camera
        c, s = math.cos(yaw), math.sin(yaw)
        # TinyRenderer loops forever on a vertex exactly in the camera's plane, and model faces lie
        # on round coordinates like cell centres: nudge the eye off them along the view.
        eye = [x + _EYE_NUDGE * c, y + _EYE_NUDGE * s, cam.height]
        at = [eye[0] + c, eye[1] + s, cam.height]
        if self.cull:
            self._show(self.in_view(np.array([[x, y, yaw]]))[0] if visible is None else visible)
        view = p.computeViewMatrix(eye, at, [0.0, 0.0, 1.0], physicsClientId=self.client)
        n = cam.resolution
        _, _, rgba, zbuf, seg = p.getCameraImage(
            n, n, view, self._proj, renderer=self._renderer, shadow=0, physicsClientId=self.client
        )
        rgb = np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(n, n, 4)[..., :3])
        seg_arr = np.asarray(seg, dtype=np.int64).reshape(n, n)
        labels = self.body_labels[np.clip(seg_arr + 1, 0, len(self.body_labels) - 1)]
        z = np.asarray(zbuf, dtype=np.float32).reshape(n, n)
        far, near = cam.max_depth, cam.near
        depth = far * near / (far - (far - near) * z)
        depth = np.where(seg_arr < 0, far, np.clip(depth, 0.0, far)).astype(np.float32)
        return rgb, labels, depth

    def in_view(self, poses: np.ndarray) -> np.ndarray:
        """Bodies whose footprint meets the horizontal field of view of each camera pose.

        The test is a wedge from the eye against each body's footprint, so it is exact sideways and
        conservative otherwise: hiding the other bodies never changes a picture.

        :param poses: (n, 3) camera (x, y, yaw)
        :return: (n, n_bodies) bool
        """
        b = self._boxes
        yaw = poses[:, 2:3, None]
        c, s = np.cos(yaw), np.sin(yaw)
        x = poses[:, 0:1, None] + _EYE_NUDGE * c
        y = poses[:, 1:2, None] + _EYE_NUDGE * s
        cx = np.stack([b[:, 0], b[:, 2], b[:, 2], b[:, 0]], axis=1)[None] - x  # (n, bodies, 4 corners)
        cy = np.stack([b[:, 1], b[:, 1], b[:, 3], b[:, 3]], axis=1)[None] - y
        fwd, side = cx * c + cy * s, cy * c - cx * s
        mid = np.arctan2(side.mean(axis=2), fwd.mean(axis=2))[..., None]
        rel = (np.arctan2(side, fwd) - mid + np.pi) % (2 * np.pi) - np.pi  # corners around the centre direction
        lo, hi = (mid + rel.min(axis=2, keepdims=True))[..., 0], (mid + rel.max(axis=2, keepdims=True))[..., 0]
        half = math.radians(self.camera.fov / 2) + _CULL_MARGIN
        seen = np.zeros(lo.shape, dtype=bool)
        for shift in (-2 * np.pi, 0.0, 2 * np.pi):  # the interval may wrap around +-pi
            seen |= (lo + shift <= half) & (hi + shift >= -half)
        px, py = x[..., 0], y[..., 0]
        inside = (b[:, 0] - 0.1 <= px) & (px <= b[:, 2] + 0.1) & (b[:, 1] - 0.1 <= py) & (py <= b[:, 3] + 0.1)
        return seen | inside

    def _show(self, mask: np.ndarray) -> None:
        """Make exactly the masked bodies visible: TinyRenderer skips transparent bodies entirely."""
        for i in np.flatnonzero(mask != self._shown):
            alpha = 1.0 if mask[i] else 0.0
            p.changeVisualShape(self._bodies[i], -1, rgbaColor=[*self._colors[i], alpha], physicsClientId=self.client)
        self._shown = mask

    @property
    def n_visual_shapes(self) -> int:
        """Visual shapes the client holds over all bodies: one per drawn part of the spec."""
        return sum(len(p.getVisualShapeData(b, physicsClientId=self.client)) for b in self._bodies)

    def close(self) -> None:
        """Release the pybullet client; safe to call twice."""
        self._finalizer()

    @property
    def closed(self) -> bool:
        """Whether the client has been released."""
        return not self._finalizer.alive
