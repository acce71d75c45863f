"""Rendering: cameras, ground-truth depth by Open3D ray casting, the view bank, and
differentiable depth with silhouette gradients (for the training loss).

- :class:`Cameras`, :func:`frame_cameras`, :func:`hand_cameras` (cameras.py)
- :func:`raycast_depth` (raycast.py): ground truth, Open3D ``RaycastingScene``
- :func:`load_views` / :func:`save_views`, :class:`ViewBank` (viewbank.py): ``views/<id>.npz``
- :func:`render`, :func:`render_depth` (diff.py): differentiable depth of a batch of meshes
"""

from dhmlite.render.cameras import (
    FIXED_VIEWS,
    Cameras,
    Framing,
    fixed_directions,
    frame_cameras,
    hand_axes,
    hand_cameras,
    look_at,
    sphere_directions,
)
from dhmlite.render.diff import DepthRender, DiffRenderSettings, render, render_depth
from dhmlite.render.raycast import camera_rays, raycast_depth
from dhmlite.render.viewbank import ViewBank, load_views, save_views

__all__ = [
    "FIXED_VIEWS", "Cameras", "DepthRender", "DiffRenderSettings", "Framing", "ViewBank",
    "camera_rays", "fixed_directions", "frame_cameras", "hand_axes", "hand_cameras", "load_views",
    "look_at", "raycast_depth", "render", "render_depth", "save_views", "sphere_directions",
]  # fmt: skip
