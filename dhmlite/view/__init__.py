"""The viewer: the hand posed in a browser (viser), from a keypoint file or live from a
keypoint stream; headless screenshots through Chromium. ``dhmlite view``.

viser is an optional dependency (``pip install dhmlite[view]``); it is imported when a
viewer is built.
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "dhmlite.view.scene": ("HandScene", "feed_lines", "skeleton_segments"),
    "dhmlite.view.browser": ("find_chromium", "HeadlessBrowser", "covered_share"),
}  # fmt: skip
__all__ = sorted(n for names in _EXPORTS.values() for n in names)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
