"""Rendering: cameras, ground-truth depth by Open3D ray casting, the view bank, and
differentiable depth with silhouette gradients (for the training loss).

- :class:`Cameras`, :func:`frame_cameras`, :func:`hand_cameras` (cameras.py)
- :func:`raycast_depth` (raycast.py): ground truth, Open3D ``RaycastingScene``
- :func:`load_views` / :func:`save_views`, :class:`ViewBank` (viewbank.py): ``views/<id>.npz``
- :func:`render`, :func:`render_depth` (diff.py): differentiable depth of a batch of meshes
- :func:`view_bank_bias`, :func:`depth_bias` (bias.py): the first-hit depth bias of a view
  bank against a studio's true surface
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "dhmlite.render.bias": ("depth_bias", "view_bank_bias"),
    "dhmlite.render.cameras": ("Cameras", "FIXED_VIEWS", "Framing", "fixed_directions", "frame_cameras", "hand_axes", "hand_cameras", "look_at", "sphere_directions"),
    "dhmlite.render.diff": ("DepthRender", "DiffRenderSettings", "render", "render_depth"),
    "dhmlite.render.raycast": ("camera_rays", "raycast_depth"),
    "dhmlite.render.viewbank": ("ViewBank", "load_views", "save_views"),
}  # fmt: skip
__all__ = sorted(n for names in _EXPORTS.values() for n in names)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
