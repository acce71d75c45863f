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
#: min_cutoff Hz, beta Hz per mm/s, d_cutoff Hz (the paper's 1 Hz). Chosen on the studio's
#: validation sequences (30 fps, 2 mm keypoint noise; ``bench/filter.py``): the pose error
#: of the closed-form solve is flat in min_cutoff from 0.05 to 0.5 Hz at beta 0.05 (the
#: noise's own speed then sets the cutoff of a still hand), and 0.5 Hz also did best
#: with 1 mm of noise. Less noisy keypoints want a larger beta (0.1 at 1 mm).
ONE_EURO_MIN_CUTOFF = 0.5
ONE_EURO_BETA = 0.05
ONE_EURO_D_CUTOFF = 1.0

_EXPORTS = {
    "dhmlite.runtime.fast": ("FastDecoder",),
    "dhmlite.runtime.filters": ("OneEuroFilter", "one_euro"),
    "dhmlite.runtime.stream": ("StreamDecoder", "decode_frames", "load_model", "read_frames"),
}  # fmt: skip
__all__ = ["FILTERS", "ONE_EURO_BETA", "ONE_EURO_D_CUTOFF", "ONE_EURO_MIN_CUTOFF", "PRECISIONS", "STREAM_FORMATS",
           *sorted(n for names in _EXPORTS.values() for n in names)]
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
