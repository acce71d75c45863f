"""Rendering: cameras, ground-truth depth by Open3D ray casting, the view bank, and
differentiable depth with silhouette gradients (for the training loss).

- :class:`Cameras`, :func:`frame_cameras`, :func:`hand_cameras` (cameras.py)
- :func:`raycast_depth` (raycast.py): ground truth, Open3D ``RaycastingScene``
- :func:`load_views` / :func:`save_views`, :class:`ViewBank` (viewbank.py): ``views/<id>.npz``
- :func:`render`, :func:`render_depth` (diff.py): differentiable depth of a batch of meshes
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "Cameras": "dhmlite.render.cameras",
    "DepthRender": "dhmlite.render.diff",
    "DiffRenderSettings": "dhmlite.render.diff",
    "FIXED_VIEWS": "dhmlite.render.cameras",
    "Framing": "dhmlite.render.cameras",
    "ViewBank": "dhmlite.render.viewbank",
    "camera_rays": "dhmlite.render.raycast",
    "fixed_directions": "dhmlite.render.cameras",
    "frame_cameras": "dhmlite.render.cameras",
    "hand_axes": "dhmlite.render.cameras",
    "hand_cameras": "dhmlite.render.cameras",
    "load_views": "dhmlite.render.viewbank",
    "look_at": "dhmlite.render.cameras",
    "raycast_depth": "dhmlite.render.raycast",
    "render": "dhmlite.render.diff",
    "render_depth": "dhmlite.render.diff",
    "save_views": "dhmlite.render.viewbank",
    "sphere_directions": "dhmlite.render.cameras",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
