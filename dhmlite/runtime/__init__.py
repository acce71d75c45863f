"""The runtime: real-time decoding (:class:`FastDecoder`), streaming keypoints to meshes,
and export to ONNX, TorchScript, glTF and mesh formats.
"""

from dhmlite._lazy import lazy_exports

#: Weight precisions of the fast path's pose corrective (see :class:`FastDecoder`).
PRECISIONS = ("fp32", "bf16", "int8", "int8w")
#: ``dhmlite decode --keypoints -``'s output formats: raw float32 frames or JSON lines.
STREAM_FORMATS = ("f32", "jsonl")

_EXPORTS = {
    "dhmlite.runtime.fast": ("FastDecoder",),
    "dhmlite.runtime.stream": ("StreamDecoder", "decode_frames", "load_model", "read_frames"),
}  # fmt: skip
__all__ = ["PRECISIONS", "STREAM_FORMATS", *sorted(n for names in _EXPORTS.values() for n in names)]
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
