"""``dhmlite decode`` and ``dhmlite export``: the real-time decode loop and the exporters.

Argument parsing and the loop only; the work is in :mod:`dhmlite.model.runtime` and
:mod:`dhmlite.model.export`.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
import torch

from dhmlite.errors import InputError
from dhmlite.hand import KEYPOINT_NAMES, N_KEYPOINTS
from dhmlite.model.runtime import PRECISIONS

log = logging.getLogger(__name__)

STREAM_FORMATS = ("f32", "jsonl")
KEYPOINT_SUFFIXES = (".npy", ".npz", ".json", ".pts")

_MODEL_HELP = (
    "RUN: a run folder written by `train` (its best checkpoint), a checkpoint .pt, or a\n"
    "hand_model/ folder or subject folder (then an untrained decoder on that template:\n"
    "skinning with near-zero correctives)."
)


# ---------------------------------------------------------------------------- loading
def load_model(spec: str | Path):
    """A :class:`~dhmlite.model.decoder.Decoder` from a run folder, a checkpoint, or a
    template folder (``hand_model/`` or a subject folder holding one); eval mode."""
    from dhmlite.model.decoder import Decoder

    p = Path(spec)
    if not p.exists():
        raise InputError("not found (expected a run folder, a checkpoint .pt or a hand_model folder)", p)
    if p.is_dir() and (p / "hand.obj").exists():
        from dhmlite.io import load_hand_model

        return Decoder(load_hand_model(p)).eval()
    if p.is_dir() and (p / "hand_model" / "hand.obj").exists() and not (p / "run.json").exists():
        from dhmlite.io import load_hand_model

        return Decoder(load_hand_model(p / "hand_model")).eval()
    from dhmlite.model.run import load_run

    return load_run(p).eval()


def _frames_from_array(arr, where) -> tuple[np.ndarray, np.ndarray]:
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1] != N_KEYPOINTS or arr.shape[2] not in (3, 4):
        raise InputError(f"expected frames of 21 keypoints, shape (T, 21, 3) or (T, 21, 4), got {arr.shape}",
                         where)  # fmt: skip
    if arr.shape[2] == 4:
        return arr[..., :3].copy(), arr[..., 3] > 0
    return arr, np.ones(arr.shape[:2], dtype=bool)


def _frame_from_json(obj, where) -> tuple[np.ndarray, np.ndarray, str | None]:
    """One frame from a parsed JSON value: a list of 21 triples (``null`` for a missing
    keypoint) or ``{"keypoints": [...], "valid": [...], "units": "mm"|"cm"|"m"}``."""
    from dhmlite.io.units import UNIT_SCALE

    units = None
    valid = None
    if isinstance(obj, dict):
        if "keypoints" not in obj:
            raise InputError("expected a 'keypoints' entry", where)
        units = obj.get("units")
        if units is not None and units not in UNIT_SCALE:
            raise InputError(f"unknown units {units!r} (use mm, cm or m)", where)
        valid = obj.get("valid")
        obj = obj["keypoints"]
    if not isinstance(obj, list):
        raise InputError(f"expected a list of 21 [x, y, z] keypoints, got {type(obj).__name__}", where)
    if len(obj) != N_KEYPOINTS:
        raise InputError(f"expected 21 keypoints, got {len(obj)}", where)
    kp = np.zeros((N_KEYPOINTS, 3))
    ok = np.ones(N_KEYPOINTS, dtype=bool)
    for i, row in enumerate(obj):
        if row is None:
            ok[i] = False
            continue
        if not isinstance(row, list | tuple) or len(row) != 3:
            raise InputError(f"keypoint {i} ({KEYPOINT_NAMES[i]}): expected [x, y, z], got {row!r}"[:200], where)
        try:
            kp[i] = [float(v) if v is not None else np.nan for v in row]
        except (TypeError, ValueError):
            raise InputError(f"keypoint {i} ({KEYPOINT_NAMES[i]}): not numbers: {row!r}"[:200], where) from None
    if valid is not None:
        v = np.asarray(valid, dtype=bool).reshape(-1)
        if v.shape != (N_KEYPOINTS,):
            raise InputError(f"'valid' must have 21 entries, got {v.size}", where)
        ok &= v
    if units is not None:
        kp = kp * UNIT_SCALE[units]
    return kp, ok, units


def read_frames(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Keypoint frames from a file or folder: ``(keypoints (T, 21, 3) mm, valid (T, 21),
    names (T,))``, right hand, DeepHandMesh's keypoint order.

    ``.npy``: ``(T, 21, 3)``, ``(T, 21, 4)`` (last column: validity) or one ``(21, 3)``
    frame; ``.npz``: ``keypoints`` (and optionally ``valid``, ``names``), or a WebXR/Leap
    capture (``joints_mm``, ``joint_names``: :mod:`dhmlite.io.realdata`); ``.json``: a list
    of frames (each 21 triples or ``{"keypoints": ...}``), ``{"frames": [...]}`` or one
    frame; ``.pts``: one DeepHandMesh frame; a folder: its ``.pts`` files in name order.
    Frames are checked one by one later (:func:`frame_error`), so one bad frame does not
    spoil a file. Units: mm, or converted from m/cm with a warning (guessed from the size).
    """
    from dhmlite.io import load_keypoints
    from dhmlite.io.files import load_npy, load_npz, read_json
    from dhmlite.io.units import guess_units, to_mm

    path = Path(path)
    if not path.exists():
        raise InputError("keypoint file not found", path)
    names = None
    units_given = False
    if path.is_dir():
        files = sorted(path.glob("*.pts"))
        if not files:
            raise InputError("no .pts files in this folder", path)
        frames = [load_keypoints(f) for f in files]
        kp = np.stack([f[0] for f in frames])
        valid = np.stack([f[1] for f in frames])
        return kp, valid, [f.stem for f in files]
    suffix = path.suffix.lower()
    if suffix == ".pts":
        k, v = load_keypoints(path)
        return k[None], v[None], [path.stem]
    if suffix == ".npy":
        kp, valid = _frames_from_array(load_npy(path), path)
    elif suffix == ".npz":
        data = load_npz(path)
        if "keypoints" not in data and "joints_mm" in data and "joint_names" in data:
            from dhmlite.io.realdata import load_real_keypoints  # WebXR / Leap captures

            cap = load_real_keypoints(path)
            names = [str(n) for n in cap.names] if cap.names is not None else None
            kp, valid = cap.keypoints, np.ones(cap.keypoints.shape[:2], dtype=bool)
            return kp, valid, names or [f"{i:06d}" for i in range(len(kp))]
        if "keypoints" not in data:
            raise InputError(f"expected an array 'keypoints' (T, 21, 3), found {list(data.keys())}", path)
        kp, valid = _frames_from_array(data["keypoints"], path)
        if "valid" in data:
            v = np.asarray(data["valid"], dtype=bool)
            if v.shape != valid.shape:
                raise InputError(f"'valid' must have shape {valid.shape}, got {v.shape}", path)
            valid = valid & v
        if "names" in data:
            names = [str(n) for n in data["names"]]
    elif suffix == ".json":
        obj = read_json(path)
        if isinstance(obj, dict) and "frames" in obj:
            obj = obj["frames"]
        single = isinstance(obj, dict) or (isinstance(obj, list) and len(obj) == N_KEYPOINTS
                                           and all(isinstance(r, list | tuple) and len(r) == 3
                                                   and not isinstance(r[0], list | dict) for r in obj if r))
        items = [obj] if single else obj
        if not isinstance(items, list) or not items:
            raise InputError("expected a list of frames", path)
        parsed = [_frame_from_json(o, f"{path} (frame {i})") for i, o in enumerate(items)]
        kp = np.stack([p[0] for p in parsed])
        valid = np.stack([p[1] for p in parsed])
        units_given = all(p[2] is not None for p in parsed)
    else:
        raise InputError(f"unknown keypoint format {suffix!r} (use .npy, .npz, .json, .pts or a folder of .pts)",
                         path)  # fmt: skip
    if not units_given:
        sel = valid & np.isfinite(kp).all(-1)
        if sel.any() and guess_units(kp[sel]) != "mm":
            kp = to_mm(kp.reshape(-1, 3), sel.reshape(-1), where=path).reshape(kp.shape)
    if names is None or len(names) != len(kp):
        names = [f"{i:06d}" for i in range(len(kp))]
    return kp, valid, names


def frame_error(kp: np.ndarray, valid: np.ndarray) -> str | None:
    """Why a ``(21, 3)`` keypoint frame can't be decoded, or None when it can."""
    if kp.shape != (N_KEYPOINTS, 3):
        return f"expected 21 keypoints of 3 coordinates, got shape {kp.shape}"
    if not valid.all():
        missing = [KEYPOINT_NAMES[i] for i in np.flatnonzero(~valid)]
        return f"missing keypoint(s) {', '.join(missing)} (the pose solve needs all 21)"
    bad = ~np.isfinite(kp).all(-1)
    if bad.any():
        return f"NaN or inf in keypoint(s) {', '.join(KEYPOINT_NAMES[i] for i in np.flatnonzero(bad))}"
    extent = float(np.ptp(kp, axis=0).max())
    if extent < 1e-6:
        return "all keypoints coincide"
    return None


# ---------------------------------------------------------------------------- decode
def decode_frames(fast, kp: np.ndarray, valid: np.ndarray, batch: int = 64, side: str = "right",
                  on_error=None) -> np.ndarray:
    """Decode ``kp (T, 21, 3)`` mm in batches: ``(T, V, 3)`` float32 mm, NaN rows for the
    frames :func:`frame_error` refuses (``on_error(index, message)`` is told of each)."""
    T = len(kp)
    out = np.full((T, fast.n_verts, 3), np.nan, dtype=np.float32)
    good = []
    for i in range(T):
        err = frame_error(kp[i], valid[i])
        if err is None:
            good.append(i)
        elif on_error is not None:
            on_error(i, err)
    good = np.asarray(good, dtype=np.int64)
    for s in range(0, len(good), batch):
        idx = good[s:s + batch]
        k = torch.as_tensor(kp[idx], dtype=torch.float32)
        try:
            v = fast.from_keypoints(k, side=side)
        except InputError as e:  # one frame the solver refuses: go frame by frame
            for i in idx:
                try:
                    out[i] = fast.from_keypoints(torch.as_tensor(kp[i:i + 1], dtype=torch.float32), side=side)[0]
                except InputError as e1:
                    if on_error is not None:
                        on_error(int(i), e1.detail)
            del e
            continue
        out[idx] = v.numpy()
    return out


class StreamDecoder:
    """The streaming loop: one JSON frame per input line -> one output frame per line.

    Input lines: a list of 21 ``[x, y, z]`` (mm; ``null`` for a missing keypoint) or
    ``{"keypoints": [...], "valid": [...], "units": "mm", "id": ...}``; blank lines are
    skipped. Output per line: ``f32``: ``V * 3`` little-endian float32 (x, y, z per vertex,
    mm; all NaN for a bad frame, so the output stays aligned with the input); ``jsonl``:
    ``{"frame": n, "id": ..., "verts": [[x, y, z], ...]}`` or ``{"frame": n, "error": ...}``.
    A bad line never stops the loop: its error goes to ``err`` (stderr).
    """

    def __init__(self, fast, fmt: str = "f32", side: str = "right", decimals: int = 3):
        if fmt not in STREAM_FORMATS:
            raise InputError(f"expected one of {STREAM_FORMATS}, got {fmt!r}", "--stream-format")
        self.fast, self.fmt, self.side, self.decimals = fast, fmt, side, decimals
        self.buffer = torch.empty(1, fast.n_verts, 3)
        self.nan = np.full((fast.n_verts, 3), np.nan, dtype="<f4").tobytes()
        self.frames = self.errors = 0

    def decode_line(self, line: str, n: int):
        """``(verts (V, 3) float32 or None, error message or None, id)`` for one line."""
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            return None, f"not valid JSON ({e.msg} at column {e.colno})", None
        fid = obj.get("id") if isinstance(obj, dict) else None
        try:
            kp, valid, _ = _frame_from_json(obj, "frame")
        except InputError as e:
            return None, e.detail, fid
        err = frame_error(kp, valid)
        if err is None:
            from dhmlite.io.units import guess_units

            if not (isinstance(obj, dict) and obj.get("units")) and guess_units(kp) != "mm":
                err = (f"looks like {guess_units(kp)}, not mm (the hand spans {np.ptp(kp, 0).max():.3g}); "
                       "give \"units\" in the frame")  # fmt: skip
        if err is not None:
            return None, err, fid
        try:
            v = self.fast.from_keypoints(torch.as_tensor(kp[None], dtype=torch.float32), out=self.buffer,
                                         side=self.side)  # fmt: skip
        except InputError as e:
            return None, e.detail, fid
        v = v[0].numpy()
        if not np.isfinite(v).all():
            return None, "the decoded mesh holds NaN (degenerate keypoints?)", fid
        return v, None, fid

    def run(self, lines, out, err) -> int:
        """Decode every line of ``lines`` to ``out`` (binary for ``f32``, text for
        ``jsonl``); errors to ``err``. Returns the number of bad frames."""
        n = 0
        for line in lines:
            if isinstance(line, bytes):
                line = line.decode("utf-8", errors="replace")
            if not line.strip():
                continue
            try:
                v, msg, fid = self.decode_line(line, n)
            except Exception as e:  # nothing crashes the loop
                v, msg, fid = None, f"internal error: {type(e).__name__}: {e}", None
            if msg is not None:
                self.errors += 1
                print(f"dhmlite decode: frame {n}: {msg}", file=err, flush=True)
            if self.fmt == "f32":
                out.write(self.nan if v is None else v.astype("<f4", copy=False).tobytes())
            else:
                rec = {"frame": n}
                if fid is not None:
                    rec["id"] = fid
                if v is None:
                    rec["error"] = msg
                else:
                    rec["verts"] = np.round(v.astype(np.float64), self.decimals).tolist()
                out.write(json.dumps(rec, separators=(",", ":")) + "\n")
            out.flush()
            n += 1
            self.frames += 1
        return self.errors


def run_decode(args) -> int:
    from dhmlite.model.runtime import FastDecoder

    if args.threads:
        torch.set_num_threads(args.threads)
    decoder = load_model(args.run)
    fast = FastDecoder.from_decoder(decoder, args.precision)
    if str(args.keypoints) == "-":
        stream = StreamDecoder(fast, args.stream_format, args.side)
        print(f"dhmlite decode: streaming; {fast.n_verts} vertices per frame"
              + (f" ({fast.n_verts * 12} bytes of float32)" if args.stream_format == "f32" else ""),
              file=sys.stderr, flush=True)  # fmt: skip
        out = sys.stdout.buffer if args.stream_format == "f32" else sys.stdout
        try:
            stream.run(sys.stdin, out, sys.stderr)
        except BrokenPipeError:
            return 0
        return 0
    kp, valid, names = read_frames(args.keypoints)
    bad = []

    def on_error(i, msg):
        bad.append({"frame": int(i), "name": names[i], "error": msg})
        print(f"dhmlite decode: frame {i} ({names[i]}): {msg}", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    verts = decode_frames(fast, kp, valid, side=args.side, on_error=on_error)
    dt = time.perf_counter() - t0
    if args.out == "-":
        out = sys.stdout.buffer if args.stream_format == "f32" else sys.stdout
        stream_out(verts, out, args.stream_format)
        return 0
    from dhmlite.io.atomic import save_npz, write_json
    from dhmlite.model.export import export_posed_meshes

    folder = Path(args.out or f"{Path(args.keypoints).stem}_decoded")
    folder.mkdir(parents=True, exist_ok=True)
    faces = fast.faces.cpu().numpy()
    if args.side == "left":
        faces = faces[:, ::-1].copy()  # mirrored meshes keep their outside out
    save_npz(folder / "verts.npz", compressed=False, verts=verts, faces=faces, names=np.asarray(names))
    if args.meshes:
        ok = [i for i in range(len(verts)) if np.isfinite(verts[i]).all()]
        export_posed_meshes(verts[ok], faces, folder / "meshes", args.meshes, [names[i] for i in ok])
    summary = {"frames": len(verts), "decoded": len(verts) - len(bad), "bad": bad,
               "verts": fast.n_verts, "seconds": round(dt, 4),
               "ms_per_frame": round(1e3 * dt / max(1, len(verts)), 4), "precision": args.precision}  # fmt: skip
    write_json(folder / "decode.json", summary)
    print(f"decoded {summary['decoded']}/{summary['frames']} frames ({summary['ms_per_frame']} ms/frame) "
          f"-> {folder}/verts.npz" + (f", {folder}/meshes/*.{args.meshes}" if args.meshes else ""))
    return 0


def stream_out(verts: np.ndarray, out, fmt: str) -> None:
    """Write ``verts (T, V, 3)`` as ``f32`` frames or ``jsonl`` records (see StreamDecoder)."""
    for i, v in enumerate(verts):
        if fmt == "f32":
            out.write(v.astype("<f4").tobytes())
        elif np.isfinite(v).all():
            out.write(json.dumps({"frame": i, "verts": np.round(v.astype(np.float64), 3).tolist()}) + "\n")
        else:
            out.write(json.dumps({"frame": i, "error": "bad frame"}) + "\n")
    out.flush()


# ---------------------------------------------------------------------------- export
def run_export(args) -> int:
    from dhmlite.model import export as ex
    from dhmlite.model.runtime import FastDecoder

    decoder = load_model(args.run)
    fmt = args.format
    default = {"onnx": "hand.onnx", "torchscript": "hand.torchscript.pt", "obj": "posed_obj",
               "ply": "posed_ply", "gltf": "hand.glb"}[fmt]  # fmt: skip
    out = Path(args.out or default)
    if fmt == "onnx":
        info = ex.export_onnx(decoder, out, check=not args.no_check, graph=args.graph)
        print(f"wrote {out} ({info['bytes'] / 1e6:.1f} MB): quaternions (B, 22, 4), root (B, 3) -> verts (B, V, 3) mm"
              + ("" if info["max_diff_mm"] is None else f"; onnxruntime vs torch max diff {info['max_diff_mm']:.2g} mm"))
        if args.from_keypoints:
            kp = _example_keypoints(decoder)[: args.keypoints_batch]
            kout = out.with_name(out.stem + "_keypoints.onnx")
            kinfo = ex.export_keypoints_onnx(decoder, kout, kp)
            if kinfo["path"]:
                print(f"wrote {kout}: keypoints ({len(kp)}, 21, 3) -> verts ({len(kp)}, V, 3) (batch fixed); "
                      f"onnxruntime vs torch max diff {kinfo['max_diff_mm']:.2g} mm")
            else:
                print(f"keypoints -> verts graph not exported: {kinfo['reason']}", file=sys.stderr)
        return 0
    if fmt == "torchscript":
        info = ex.export_torchscript(decoder, out, check=not args.no_check)
        print(f"wrote {out} ({info['bytes'] / 1e6:.1f} MB): torch.jit.load(path)(quaternions, root) -> verts")
        return 0
    fast = FastDecoder.from_decoder(decoder)
    kp = valid = names = None
    if args.keypoints:
        kp, valid, names = read_frames(args.keypoints)

    def on_error(i, msg):
        print(f"dhmlite export: frame {i} ({names[i]}): {msg}", file=sys.stderr)

    if fmt in ("obj", "ply"):
        if kp is None:
            with torch.inference_mode():
                verts = fast(torch.tensor([[1.0, 0, 0, 0]]).repeat(1, fast.n_joints, 1))
            names = ["rest"]
        else:
            verts = decode_frames(fast, kp, valid, on_error=on_error)
            ok = np.isfinite(verts).all((1, 2))
            verts, names = verts[ok], [n for n, o in zip(names, ok, strict=True) if o]
        paths = ex.export_posed_meshes(verts, fast.faces, out, fmt, names)
        print(f"wrote {len(paths)} {fmt.upper()} mesh(es) to {out}/")
        return 0
    # gltf
    poses = root = None
    if kp is not None:
        ok = np.array([frame_error(kp[i], valid[i]) is None for i in range(len(kp))])
        for i in np.flatnonzero(~ok):
            on_error(int(i), frame_error(kp[i], valid[i]))
        with torch.inference_mode():
            pose = fast.solve(torch.as_tensor(kp[ok], dtype=torch.float32))
        poses, root = pose.quaternions, pose.root
    if out.suffix.lower() not in (".gltf", ".glb"):
        out = out.with_suffix(".glb")
    info = ex.export_gltf(fast.hand(), out, poses=poses, root=root, fps=args.fps, scale=args.scale)
    print(f"wrote {out} ({info['bytes'] / 1e6:.2f} MB): {info['verts']} vertices, {info['joints']} joints"
          + (f", an animation of {len(poses)} frames at {args.fps:g} fps" if poses is not None else ""))
    return 0


def _example_keypoints(decoder) -> torch.Tensor:
    """A few plausible keypoint frames for the decoder's skeleton (for tracing/checking)."""
    from dhmlite.hand import KEYPOINT_TO_JOINT
    from dhmlite.model.kinematics import forward_kinematics, quaternion_to_matrix
    from dhmlite.model.runtime import random_quaternions

    q = random_quaternions(64, decoder.n_joints, 0.4, torch.Generator().manual_seed(3))
    G = forward_kinematics(quaternion_to_matrix(q), decoder.bind, decoder.parents)
    return G[:, list(KEYPOINT_TO_JOINT), :3, 3].float()


# ---------------------------------------------------------------------------- parsers
def register(sub, formatter):
    p = sub.add_parser(
        "decode",
        help="pose the hand from keypoints: a file of frames, or a stream on stdin",
        description=(
            "Decode keypoint frames into posed meshes: 21 keypoints (mm, DeepHandMesh's order:\n"
            "thumb tip first, wrist last) -> pose solve -> decoder -> vertices, on the fast path\n"
            "(identity corrective baked in, FK per tree level, fused LBS).\n\n"
            + _MODEL_HELP + "\n\n"
            "From a file (--keypoints FILE): .npy (T, 21, 3), .npz ('keypoints', or a WebXR/Leap\n"
            "capture), .json (a list of frames), a .pts file or a folder of .pts files. Writes OUT/verts.npz (verts\n"
            "(T, V, 3) float32 mm, faces, names; NaN for bad frames), OUT/decode.json and, with\n"
            "--meshes, OUT/meshes/<name>.ply|obj. --out - writes the frames to stdout instead.\n\n"
            "Streaming (--keypoints -): one JSON frame per line on stdin, a list of 21 [x, y, z]\n"
            "(null for a missing keypoint) or {\"keypoints\": [...], \"units\": \"mm\", \"id\": ...};\n"
            "one frame out per line on stdout, flushed: --stream-format f32 writes V*3\n"
            "little-endian float32 (NaN for a bad frame), jsonl writes {\"frame\", \"verts\"} or\n"
            "{\"frame\", \"error\"}. A bad line (NaN, missing keypoints, wrong count, not JSON)\n"
            "prints an error for that frame on stderr and the stream goes on.\n\n"
            "On a busy machine (more runnable processes than cores) use --threads 1 or set\n"
            "OMP_WAIT_POLICY=PASSIVE: spinning OpenMP workers can make a frame 10-20x slower.\n\n"
            "example:  producer | dhmlite decode RUN --keypoints - --stream-format jsonl"
        ),
        formatter_class=formatter,
    )
    p.add_argument("run", metavar="RUN", help="run folder, checkpoint .pt, or hand_model/subject folder")
    p.add_argument("--keypoints", "-k", required=True, metavar="FILE|-", help="keypoint frames, or - for stdin")
    p.add_argument("--out", "-o", default=None, metavar="DIR|-",
                   help="output folder (default: <keypoints>_decoded), or - for stdout (streaming: always stdout)")
    p.add_argument("--stream-format", choices=STREAM_FORMATS, default="f32",
                   help="stdout format: raw float32 frames or JSON lines")
    p.add_argument("--meshes", choices=("ply", "obj"), default=None, help="also write one mesh per frame")
    p.add_argument("--side", choices=("right", "left"), default="right",
                   help="left: mirror the keypoints into right-hand space and the meshes back")
    p.add_argument("--precision", choices=PRECISIONS, default="fp32",
                   help="bf16: pose corrective's last layer in bfloat16 (faster batches); int8: int8 weights, "
                        "uint8 activations (fbgemm); int8w: int8 weights, bfloat16 activations "
                        "(torch._weight_int8pack_mm); see bench/decode.py for speed and error")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.set_defaults(func=run_decode)

    e = sub.add_parser(
        "export",
        help="export the decoder (ONNX, TorchScript), posed meshes (OBJ/PLY) or a skinned glTF",
        description=(
            "Export a trained hand.\n\n" + _MODEL_HELP + "\n\n"
            "  onnx         quaternions (B, 22, 4) w,x,y,z + root (B, 3) mm -> verts (B, V, 3) mm; checked\n"
            "               against torch with onnxruntime (refused above 1e-3 mm). --from-keypoints\n"
            "               also writes OUT_keypoints.onnx: keypoints (N, 21, 3) -> verts, the pose\n"
            "               solve included (its SVD palm fit replaced by Horn's method), batch N fixed.\n"
            "  torchscript  the same signature, traced (torch.jit.load).\n"
            "  obj, ply     posed meshes, one per frame of --keypoints (the rest pose without), in OUT/.\n"
            "  gltf         .glb (default) or .gltf: the personalised rest mesh (the decoder's mesh at\n"
            "               the rest pose: template + identity corrective + the pose corrective there,\n"
            "               zero with pose_input 'relative') with its skin: one node per joint in the bind hierarchy,\n"
            "               inverse bind matrices, 4 weights per vertex; metres (glTF's unit) unless\n"
            "               --scale 1; with --keypoints an animation of those frames. The pose\n"
            "               corrective is not part of a glTF skin.\n"
        ),
        formatter_class=formatter,
    )
    e.add_argument("run", metavar="RUN", help="run folder, checkpoint .pt, or hand_model/subject folder")
    e.add_argument("--format", "-f", required=True, choices=("onnx", "torchscript", "obj", "ply", "gltf"))
    e.add_argument("--out", "-o", default=None, metavar="PATH",
                   help="file (onnx, torchscript, gltf) or folder (obj, ply); default hand.onnx, "
                        "hand.torchscript.pt, hand.glb, posed_obj/, posed_ply/")
    e.add_argument("--keypoints", "-k", default=None, metavar="FILE", help="frames to pose (obj, ply, gltf)")
    e.add_argument("--fps", type=float, default=30.0, help="gltf animation frame rate")
    e.add_argument("--scale", type=float, default=1e-3, help="gltf: mm -> file units (1e-3: metres)")
    e.add_argument("--from-keypoints", action="store_true", help="onnx: also try the keypoints -> verts graph")
    e.add_argument("--graph", choices=("fast", "decoder"), default="fast",
                   help="onnx: the baked fast path (identity corrective folded in; smaller, faster) "
                        "or the Decoder's own forward")
    e.add_argument("--keypoints-batch", type=int, default=1, choices=range(1, 65), metavar="1..64",
                   help="onnx --from-keypoints: the (fixed) batch size of that graph")
    e.add_argument("--no-check", action="store_true", help="onnx/torchscript: skip the check against torch")
    e.set_defaults(func=run_export)
