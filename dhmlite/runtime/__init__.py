"""The runtime: real-time decoding (:class:`FastDecoder`), streaming keypoints to meshes,
keypoint stream filters (:class:`OneEuroFilter`), and export to ONNX, TorchScript, glTF
and mesh formats.
"""

from dhmlite._lazy import lazy_exports

#: Weight precisions of the fast path's pose corrective (see :class:`FastDecoder`).
PRECISIONS = ("fp32", "bf16", "int8", "int8w")
#: ``dhmlite decode --keypoints -``'s output formats: raw float32 frames or JSON lines.
STREAM_FORMATS = ("f32", "jsonl")
#: Keypoint filters of ``dhmlite decode --filter`` (:mod:`dhmlite.runtime.filters`).
FILTERS = ("none", "one-euro")
#: The One Euro filter's defaults (:class:`~dhmlite.runtime.filters.OneEuroFilter`):
#: min_cutoff Hz, beta per mm/s, d_cutoff Hz. See bench/filter.py for how they were chosen.
ONE_EURO_MIN_CUTOFF = 1.0
ONE_EURO_BETA = 0.01
ONE_EURO_D_CUTOFF = 1.0

_EXPORTS = {
    "dhmlite.runtime.fast": ("FastDecoder",),
    "dhmlite.runtime.filters": ("OneEuroFilter", "one_euro"),
    "dhmlite.runtime.stream": ("StreamDecoder", "decode_frames", "load_model", "read_frames"),
}  # fmt: skip
__all__ = ["FILTERS", "ONE_EURO_BETA", "ONE_EURO_D_CUTOFF", "ONE_EURO_MIN_CUTOFF", "PRECISIONS", "STREAM_FORMATS",
           *sorted(n for names in _EXPORTS.values() for n in names)]
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
