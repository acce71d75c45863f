"""Pinhole cameras (OpenCV convention) and the rules that place them around a hand.

Conventions (DESIGN.md): a world point ``x`` (mm) maps to camera coordinates ``R x + t``
(x right, y down, z forward); the image point of camera coordinates ``X`` is ``K X / X_z``;
pixel ``[v, u]`` (row ``v``, column ``u``) samples the ray through the image point
``(u, v)``, i.e. ``K^-1 (u, v, 1)``: integer pixel centres, the image spanning
``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.

Placing cameras around a hand (:func:`frame_cameras`): the camera centre lies at
``distance`` mm from the hand's centre along a view direction, looks at the centre, and
its intrinsics are chosen per view so that the points that define the hand (the 21
keypoints, each grown by ``pad_mm``) fill the image with a ``scale`` margin, as
DeepHandMesh crops its images around the projected joints. Framing from the keypoints
(not from the scan) keeps a scan's forearm from dictating the crop; the same function
frames a predicted mesh's cameras when needed, though training and evaluation simply
reuse the ground truth's stored cameras.

View directions: :func:`sphere_directions` (seeded, uniform on the sphere) and
:func:`fixed_directions`, the four evaluation views in the hand's own frame
(:data:`FIXED_VIEWS`: ``top`` sees the back of the hand, ``bottom`` the palm, ``left``
the thumb (radial) side, ``right`` the little-finger (ulnar) side).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dhmlite.checks import check_finite, check_shape
from dhmlite.errors import InputError
from dhmlite.rig.hand import KEYPOINT_NAMES

#: The four fixed evaluation views, in the order :func:`fixed_directions` returns them.
FIXED_VIEWS: tuple[str, ...] = ("top", "bottom", "left", "right")

_KP = {name: i for i, name in enumerate(KEYPOINT_NAMES)}


@dataclass
class Cameras:
    """``N`` pinhole cameras sharing one image size.

    Attributes:
        K: ``(N, 3, 3)`` float64 intrinsics (fx, fy, cx, cy; pixels).
        R: ``(N, 3, 3)`` float64 world-to-camera rotations.
        t: ``(N, 3)`` float64 world-to-camera translations, mm.
        height, width: image size in pixels.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    height: int
    width: int

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=np.float64)
        self.R = np.asarray(self.R, dtype=np.float64)
        self.t = np.asarray(self.t, dtype=np.float64)
        if self.K.ndim == 2:
            self.K, self.R, self.t = self.K[None], self.R[None], self.t[None]
        sizes = check_shape(self.K, ("N", 3, 3), "cameras.K")
        check_shape(self.R, (sizes["N"], 3, 3), "cameras.R")
        check_shape(self.t, (sizes["N"], 3), "cameras.t")
        for name in ("K", "R", "t"):
            check_finite(getattr(self, name), f"cameras.{name}")
        self.height, self.width = int(self.height), int(self.width)
        if self.height < 1 or self.width < 1:
            raise InputError(f"image size must be >= 1, got {self.height}x{self.width}", "cameras")

    def __len__(self) -> int:
        return len(self.K)

    def __getitem__(self, index) -> Cameras:
        """A subset (int, slice, index array or boolean mask) as :class:`Cameras`."""
        index = np.atleast_1d(np.arange(len(self))[index])
        return Cameras(self.K[index], self.R[index], self.t[index], self.height, self.width)

    @staticmethod
    def stack(cameras: list[Cameras]) -> Cameras:
        """Concatenate camera sets of one image size."""
        if not cameras:
            raise InputError("nothing to stack", "cameras")
        h, w = cameras[0].height, cameras[0].width
        if any((c.height, c.width) != (h, w) for c in cameras):
            raise InputError("cameras of different image sizes cannot be stacked", "cameras")
        return Cameras(np.concatenate([c.K for c in cameras]), np.concatenate([c.R for c in cameras]),
                       np.concatenate([c.t for c in cameras]), h, w)  # fmt: skip

    @property
    def centers(self) -> np.ndarray:
        """``(N, 3)`` camera centres in the world, mm (``-R^T t``)."""
        return -np.einsum("nji,nj->ni", self.R, self.t)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Image coordinates of world ``points (P, 3)`` in every view.

        Returns ``uv (N, P, 2)`` pixels (column, row) and ``z (N, P)`` camera depth, mm.
        """
        points = np.asarray(points, dtype=np.float64)
        check_shape(points, ("P", 3), "points")
        cam = np.einsum("nij,pj->npi", self.R, points) + self.t[:, None]
        img = np.einsum("nij,npj->npi", self.K, cam)
        return img[..., :2] / img[..., 2:], cam[..., 2]

    def ray_matrices(self) -> np.ndarray:
        """``(N, 3, 3)`` ``M = R^T K^-1``: ``M (u, v, 1)`` is the world direction of pixel
        ``[v, u]``, scaled to unit camera z (so a hit at ``s`` along it has depth ``s``)."""
        return np.einsum("nji,njk->nik", self.R, np.linalg.inv(self.K))

    def to_torch(self, dtype=None, device=None) -> tuple:
        """``(K, R, t)`` as torch tensors of shapes ``(N, 3, 3), (N, 3, 3), (N, 3)``."""
        import torch

        dtype = dtype or torch.float32
        return tuple(torch.as_tensor(a, dtype=dtype, device=device) for a in (self.K, self.R, self.t))

    def arrays(self) -> dict:
        """The arrays and size as a dict (what the view bank stores)."""
        return {"K": self.K, "R": self.R, "t": self.t,
                "image_size": np.array([self.height, self.width], dtype=np.int64)}  # fmt: skip


def look_at(eyes: np.ndarray, target: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``R (N, 3, 3), t (N, 3)`` of cameras at ``eyes (N, 3)`` looking at
    ``target (3,)`` or ``(N, 3)``, with the image's up (-y) as close to ``up (3,)`` or
    ``(N, 3)`` as it can be. Where ``up`` is parallel to the view, a perpendicular is used."""
    eyes = np.asarray(eyes, dtype=np.float64)
    check_shape(eyes, ("N", 3), "eyes")
    z = np.broadcast_to(np.asarray(target, dtype=np.float64), eyes.shape) - eyes
    z = z / np.linalg.norm(z, axis=1, keepdims=True)
    up = np.broadcast_to(np.asarray(up, dtype=np.float64), eyes.shape)
    y = -(up - np.sum(up * z, axis=1, keepdims=True) * z)
    norm = np.linalg.norm(y, axis=1, keepdims=True)
    bad = norm[:, 0] < 1e-6
    if bad.any():  # up parallel to the view: any perpendicular will do
        alt = np.where(np.abs(z[bad, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        y[bad] = alt - np.sum(alt * z[bad], axis=1, keepdims=True) * z[bad]
        norm[bad] = np.linalg.norm(y[bad], axis=1, keepdims=True)
    y = y / norm
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=1)  # rows: camera axes in world coordinates
    t = -np.einsum("nij,nj->ni", R, eyes)
    return R, t


def sphere_directions(n: int, seed: int = 0) -> np.ndarray:
    """``(n, 3)`` unit vectors, uniform on the sphere, reproducible from ``seed``."""
    d = np.random.default_rng(seed).normal(size=(int(n), 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def hand_axes(keypoints: np.ndarray) -> np.ndarray:
    """The hand's own frame from its 21 keypoints (DeepHandMesh order, right hand).

    Returns ``(3, 3)`` rows: ``finger`` (wrist towards the middle finger's base),
    ``radial`` (towards the thumb side, across the palm, orthogonal to ``finger``) and
    ``palmar`` (out of the palm: ``radial x finger``).
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    check_shape(kp, (21, 3), "keypoints")
    finger = kp[_KP["b_r_middle1"]] - kp[_KP["b_r_wrist"]]
    finger /= max(np.linalg.norm(finger), 1e-9)
    radial = kp[_KP["b_r_index1"]] - kp[_KP["b_r_pinky1"]]
    radial -= radial @ finger * finger
    n = np.linalg.norm(radial)
    if n < 1e-6:
        raise InputError("the index and little-finger bases coincide: no palm to frame", "keypoints")
    radial /= n
    return np.stack([finger, radial, np.cross(radial, finger)])


def fixed_directions(keypoints: np.ndarray) -> np.ndarray:
    """``(4, 3)`` directions from the hand towards the cameras of :data:`FIXED_VIEWS`."""
    finger, radial, palmar = hand_axes(keypoints)
    return np.stack([-palmar, palmar, radial, -radial])


@dataclass(frozen=True)
class Framing:
    """How :func:`frame_cameras` places a camera around the hand.

    Attributes:
        distance: camera centre to the hand's centre, mm (default 500).
        pad_mm: how far the skin reaches beyond the keypoints, mm (default 15): each
            keypoint's image footprint is grown by this much at its depth.
        scale: margin on the grown box (default 1.1: the hand spans 1/1.1 of the image).
    """

    distance: float = 500.0
    pad_mm: float = 15.0
    scale: float = 1.1

    def __post_init__(self):
        if not (self.distance > 0 and self.pad_mm >= 0 and self.scale > 0):
            raise InputError(f"expected distance > 0, pad_mm >= 0, scale > 0, got {self}", "framing")


def frame_cameras(
    points: np.ndarray,
    directions: np.ndarray,
    height: int,
    width: int | None = None,
    framing: Framing = Framing(),
    up: np.ndarray | None = None,
) -> Cameras:
    """Perspective cameras around a hand so that it fills each image.

    Args:
        points: ``(P, 3)`` mm, the points to frame (a frame's 21 keypoints).
        directions: ``(N, 3)`` from the hand's centre towards each camera (normalised here).
        height, width: image size (``width`` defaults to ``height``).
        framing: distance and margins (:class:`Framing`).
        up: ``(3,)`` world vector the images' up should follow; default: the keypoints'
            finger direction when ``P == 21``, else world +z.

    Returns:
        :class:`Cameras` with square pixels (``fx == fy``) whose image holds every point's
        footprint (the point grown by ``framing.pad_mm``) inside the central
        ``1 / framing.scale`` of the image.
    """
    points = np.asarray(points, dtype=np.float64)
    check_shape(points, ("P", 3), "points")
    check_finite(points, "points")
    directions = np.asarray(directions, dtype=np.float64)
    check_shape(directions, ("N", 3), "directions")
    norm = np.linalg.norm(directions, axis=1, keepdims=True)
    if (norm < 1e-9).any():
        raise InputError("a view direction has zero length", "directions")
    width = height if width is None else width
    if up is None:
        up = hand_axes(points)[0] if len(points) == 21 else np.array([0.0, 0.0, 1.0])
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = (lo + hi) / 2
    eyes = centre + framing.distance * directions / norm
    R, t = look_at(eyes, centre, up)
    cam = np.einsum("nij,pj->npi", R, points) + t[:, None]  # (N, P, 3)
    z = cam[..., 2]
    if (z <= framing.pad_mm).any():
        raise InputError(f"the camera at {framing.distance} mm sits inside the hand; increase "
                         "framing.distance", "framing")  # fmt: skip
    xy = cam[..., :2] / z[..., None]
    grow = framing.pad_mm / z  # (N, P): the pad's footprint in normalised image units
    box_lo = (xy - grow[..., None]).min(axis=1)
    box_hi = (xy + grow[..., None]).max(axis=1)
    mid = (box_lo + box_hi) / 2
    half = (box_hi - box_lo) / 2 * framing.scale  # (N, 2)
    f = np.minimum(width / (2 * half[:, 0]), height / (2 * half[:, 1]))
    K = np.zeros((len(directions), 3, 3))
    K[:, 0, 0] = K[:, 1, 1] = f
    K[:, 0, 2] = (width - 1) / 2 - f * mid[:, 0]
    K[:, 1, 2] = (height - 1) / 2 - f * mid[:, 1]
    K[:, 2, 2] = 1
    return Cameras(K, R, t, height, width)


def hand_cameras(
    keypoints: np.ndarray,
    n_views: int,
    size: int | tuple[int, int],
    seed: int = 0,
    framing: Framing = Framing(),
) -> tuple[Cameras, np.ndarray]:
    """The view bank's cameras for one frame: ``n_views`` seeded random views on the
    sphere, then the 4 fixed views (:data:`FIXED_VIEWS`), all framed on ``keypoints``.

    Returns ``(cameras (n_views + 4), fixed (4,) int64)``, ``fixed`` the indices of the
    fixed views (the last four).
    """
    h, w = (size, size) if np.isscalar(size) else size
    dirs = np.concatenate([sphere_directions(n_views, seed), fixed_directions(keypoints)])
    cams = frame_cameras(keypoints, dirs, int(h), int(w), framing)
    return cams, np.arange(n_views, n_views + 4, dtype=np.int64)
