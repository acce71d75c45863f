"""``dhmlite decode`` and ``dhmlite export``: argument parsing and the calls; the work is in
:mod:`dhmlite.runtime.stream`, :mod:`dhmlite.runtime.fast` and :mod:`dhmlite.runtime.export`.
The stage is imported when a command runs, so ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from dhmlite.pose import POSE_METHODS
from dhmlite.runtime import (
    FILTERS,
    ONE_EURO_BETA,
    ONE_EURO_D_CUTOFF,
    ONE_EURO_MIN_CUTOFF,
    PRECISIONS,
    STREAM_FORMATS,
)

_MODEL_HELP = (
    "RUN: a run folder written by `train` (its best checkpoint), a checkpoint .pt, or a\n"
    "hand_model/ folder or subject folder: then no trained model (a warning says so), the\n"
    "template posed by skinning alone (no correctives), with a subject folder's mean bone\n"
    "lengths over its training keypoints (as `train` computes them), else the template's."
)


class _Given(argparse.Action):
    """Store the value and note that the flag was given (``args.given_flags``)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        namespace.given_flags = (getattr(namespace, "given_flags", None) or set()) | {option_string}


def add_pose_solve(p) -> None:
    """``--pose-solve`` as decode, export and view take it (the fitted solve by default)."""
    p.add_argument("--pose-solve", choices=POSE_METHODS, default="fit",
                   help="keypoints -> pose: fit (least squares with joint limits on top of the closed form; "
                        "more accurate on noisy keypoints, and takes frames missing keypoints) or closed (the "
                        "paper's closed form alone; faster)")


def keypoint_filter(args):
    """The filter ``decode --filter`` asks for (a fresh one), or None; ``--min-cutoff`` or
    ``--beta`` without ``--filter one-euro`` is refused (a flag given is the user's)."""
    from dhmlite.errors import InputError

    if args.filter == "none":
        given = sorted(getattr(args, "given_flags", None) or ())
        if given:
            raise InputError("only the One Euro filter takes it: add --filter one-euro", given[0])
        return None
    from dhmlite.runtime.filters import OneEuroFilter

    try:
        return OneEuroFilter(args.min_cutoff, args.beta, ONE_EURO_D_CUTOFF, args.fps)
    except InputError as e:  # name the flag, not the parameter
        raise InputError(e.detail, "--" + str(e.where).replace("_", "-")) from None


def filter_summary(filt) -> dict | None:
    return None if filt is None else {"name": "one-euro", "min_cutoff": filt.min_cutoff, "beta": filt.beta,
                                      "d_cutoff": filt.d_cutoff, "fps": filt.fps}  # fmt: skip


def run_pose_library(spec):
    """The pose library of the run behind ``spec`` (a run folder or one of its
    checkpoints), or None (a template, or a run without ``pose_library.npy``)."""
    from dhmlite.model.run import RUN_JSON, read_pose_library, run_folder

    folder = run_folder(spec)
    return read_pose_library(folder) if (folder / RUN_JSON).exists() else None


def run_decode(args) -> int:
    import numpy as np
    import torch

    from dhmlite.io.atomic import save_npz, write_json
    from dhmlite.runtime.export import export_posed_meshes
    from dhmlite.runtime.fast import FastDecoder
    from dhmlite.runtime.stream import (
        StreamDecoder,
        decode_frames,
        filter_frames,
        load_model,
        read_frames,
        stream_out,
    )

    filt = keypoint_filter(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    decoder = load_model(args.run)
    fast = FastDecoder.from_decoder(decoder, args.precision, pose_solve=args.pose_solve)
    fast.pose_library = run_pose_library(args.run)
    if str(args.keypoints) == "-":
        stream = StreamDecoder(fast, args.stream_format, args.side, keypoint_filter=filt)
        how = "" if filt is None else (f"; One Euro filter (min cutoff {filt.min_cutoff:g} Hz, beta {filt.beta:g}, "
                                       f"{filt.fps:g} fps where a line has no \"t\")")  # fmt: skip
        print(f"dhmlite decode: streaming; {fast.n_verts} vertices per frame"
              + (f" ({fast.n_verts * 12} bytes of float32)" if args.stream_format == "f32" else "")
              + f"; pose solve {fast.pose_solve}" + how, file=sys.stderr, flush=True)  # fmt: skip
        out = sys.stdout.buffer if args.stream_format == "f32" else sys.stdout
        try:
            stream.run(sys.stdin, out, sys.stderr)
        except BrokenPipeError:
            return 0
        return 0
    kp, valid, names = read_frames(args.keypoints, args.units)
    bad = []

    def on_error(i, msg):
        bad.append({"frame": int(i), "name": names[i], "error": msg})
        print(f"dhmlite decode: frame {i} ({names[i]}): {msg}", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    if filt is not None:
        kp = filter_frames(fast, kp, valid, filt, side=args.side)
    verts = decode_frames(fast, kp, valid, side=args.side, on_error=on_error, where=args.keypoints)
    dt = time.perf_counter() - t0
    if args.out == "-":
        out = sys.stdout.buffer if args.stream_format == "f32" else sys.stdout
        stream_out(verts, out, args.stream_format)
        return 0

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
               "ms_per_frame": round(1e3 * dt / max(1, len(verts)), 4), "precision": args.precision,
               "pose_solve": fast.pose_solve, "filter": filter_summary(filt)}  # fmt: skip
    write_json(folder / "decode.json", summary)
    print(f"decoded {summary['decoded']}/{summary['frames']} frames ({summary['ms_per_frame']} ms/frame) "
          f"-> {folder}/verts.npz" + (f", {folder}/meshes/*.{args.meshes}" if args.meshes else ""))
    return 0


def run_export(args) -> int:
    import numpy as np
    import torch

    from dhmlite.errors import InputError
    from dhmlite.runtime import export as ex
    from dhmlite.runtime.fast import FastDecoder
    from dhmlite.runtime.stream import (
        check_side_of_frames,
        check_size_of_frames,
        decode_frames,
        frame_error,
        load_model,
        read_frames,
    )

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
            kp = ex.example_keypoints(decoder)[: args.keypoints_batch]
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
    fast = FastDecoder.from_decoder(decoder, pose_solve=args.pose_solve)
    kp = valid = names = None
    if args.keypoints:
        kp, valid, names = read_frames(args.keypoints, args.units)

    def on_error(i, msg):
        print(f"dhmlite export: frame {i} ({names[i]}): {msg}", file=sys.stderr)

    left = args.side == "left"
    if fmt in ("obj", "ply"):
        if kp is None:
            with torch.inference_mode():
                verts = fast(torch.tensor([[1.0, 0, 0, 0]]).repeat(1, fast.n_joints, 1)).numpy()
            if left:
                verts = verts * np.array([-1.0, 1.0, 1.0], dtype=verts.dtype)
            names = ["rest"]
        else:
            verts = decode_frames(fast, kp, valid, side=args.side, on_error=on_error, where=args.keypoints)
            ok = np.isfinite(verts).all((1, 2))
            verts, names = verts[ok], [n for n, o in zip(names, ok, strict=True) if o]
        faces = fast.faces.cpu().numpy()
        paths = ex.export_posed_meshes(verts, faces[:, ::-1].copy() if left else faces, out, fmt, names)
        print(f"wrote {len(paths)} {fmt.upper()} mesh(es) to {out}/")
        return 0
    # gltf: the right hand's skin and poses (left frames mirrored into right-hand space),
    # mirrored as a whole for a left hand
    poses = root = None
    if kp is not None:
        check_size_of_frames(fast, kp, valid, args.keypoints)
        check_side_of_frames(fast, kp, valid, args.side, args.keypoints)
        solved = []
        for i in range(len(kp)):
            err = frame_error(kp[i], valid[i])
            if err is None:
                try:
                    with torch.inference_mode():
                        solved.append(fast.solve(torch.as_tensor(kp[i:i + 1], dtype=torch.float32), side=args.side))
                except InputError as e:
                    err = e.detail
            if err is not None:
                on_error(i, err)
        if solved:
            poses = torch.cat([p.quaternions for p in solved])
            root = torch.cat([p.root for p in solved])
    hand = fast.hand()
    if left:
        hand, poses, root = ex.mirror_skin(hand, poses, root)
    if out.suffix.lower() not in (".gltf", ".glb"):
        out = out.with_suffix(".glb")
    if getattr(fast, "skinning", "lbs") != "lbs":
        print(f"note: this model skins by {fast.skinning.upper()}; a glTF skin is linear blend "
              "skinning, so viewers pose it by LBS (bent joints lose some volume there)", file=sys.stderr)
    info = ex.export_gltf(hand, out, poses=poses, root=root, fps=args.fps, scale=args.scale)
    print(f"wrote {out} ({info['bytes'] / 1e6:.2f} MB): {info['verts']} vertices, {info['joints']} joints"
          + (f", an animation of {len(poses)} frames at {args.fps:g} fps" if poses is not None else ""))
    return 0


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
            "capture), .json (a list of frames), a .pts file or a folder of .pts files; in mm, or\n"
            "--units, or each frame's units guessed from its hand's size (wrist to middle-finger MCP),\n"
            "never from how far the hand moves: frames that disagree, or a hand more than 2x the\n"
            "template's size either way, are refused. Writes OUT/verts.npz (verts\n"
            "(T, V, 3) float32 mm, faces, names; NaN for bad frames), OUT/decode.json and, with\n"
            "--meshes, OUT/meshes/<name>.ply|obj. --out - writes the frames to stdout instead.\n\n"
            "Streaming (--keypoints -): one JSON frame per line on stdin, a list of 21 [x, y, z]\n"
            "(null for a missing keypoint) or {\"keypoints\": [...], \"units\": \"mm\", \"id\": ...};\n"
            "one frame out per line on stdout, flushed: --stream-format f32 writes V*3\n"
            "little-endian float32 (NaN for a bad frame), jsonl writes {\"frame\", \"verts\"} or\n"
            "{\"frame\", \"error\"}. A bad line (NaN, missing keypoints, wrong count, not JSON, a\n"
            "hand of the other side than --side) prints an error for that frame on stderr and the\n"
            "stream goes on.\n\n"
            "Handedness: each frame's palm is compared with the template's; a left hand given as\n"
            "right (or the reverse) is a bad frame, and a file whose frames all are the other\n"
            "hand is refused with a message to pass --side.\n\n"
            "Filtering (--filter one-euro): the keypoints of each good frame go through a One Euro\n"
            "filter (Casiez et al., CHI 2012: a low-pass filter whose cutoff rises with speed, so\n"
            "a still hand stops jittering and a fast one does not lag) before the pose solve, in\n"
            "frame order, at --fps frames a second (streaming: at a line's \"t\", seconds, where it\n"
            "has one). Bad frames do not feed it; the filter resumes from its state after them.\n"
            "The defaults were tuned on the studio's validation sequences at 30 fps with 2 mm\n"
            "keypoint noise (bench/filter.py); a noisier or faster source may want others.\n\n"
            "Pose solve (--pose-solve): fit (the default), least squares of the keypoints with the\n"
            "hand's joint limits, started from the paper's closed form (on the studio's keypoints,\n"
            "2 mm noise, the hand it poses is 1.94 mm from the truth against the closed form's\n"
            "2.71; 1.3-1.8 ms more a frame); closed, the paper's closed form alone. With fit, a\n"
            "frame's missing keypoints (NaN in a stream) are filled from the nearest of the\n"
            "training poses the run keeps (RUN/pose_library.npy) and left to the fit. The fit\n"
            "assumes a hand's joints (hinges, limits): for keypoints of poses no hand takes (a\n"
            "test rig's random rotations, say) use closed, which assumes none of them.\n\n"
            "On a busy machine (more runnable processes than cores) use --threads 1 or set\n"
            "OMP_WAIT_POLICY=PASSIVE: spinning OpenMP workers can make a frame 10-20x slower.\n\n"
            "examples:\n"
            "  producer | dhmlite decode RUN --keypoints - --stream-format jsonl\n"
            "  dhmlite decode RUN -k - --filter one-euro < studio/keypoints/sequences/seq00_fist.jsonl"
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
                   help="left: mirror the keypoints into right-hand space and the meshes back. Frames whose "
                        "palm is the other hand's are refused (a file all of them: exit 2, naming --side)")
    p.add_argument("--units", choices=("mm", "cm", "m"), default=None,
                   help="units of the keypoint file; unset: guessed per frame from the hand's size, wrist to "
                        "middle-finger MCP (a file whose frames disagree is refused)")
    p.add_argument("--precision", choices=PRECISIONS, default="fp32",
                   help="bf16: pose corrective's last layer in bfloat16 (faster batches); int8: int8 weights, "
                        "uint8 activations (fbgemm); int8w: int8 weights, bfloat16 activations "
                        "(torch._weight_int8pack_mm); see bench/decode.py for speed and error")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--filter", choices=FILTERS, default="none",
                   help="smooth the keypoints over time before the pose solve: none, or one-euro "
                        "(the One Euro filter; see above)")
    p.add_argument("--min-cutoff", type=float, default=ONE_EURO_MIN_CUTOFF, metavar="HZ", action=_Given,
                   help="One Euro: the cutoff frequency for a still hand, Hz; lower removes more jitter and lags "
                        "more")
    p.add_argument("--beta", type=float, default=ONE_EURO_BETA, metavar="X", action=_Given,
                   help="One Euro: how fast the cutoff rises with the keypoints' speed, Hz per mm/s; higher lags "
                        "less on fast motion and lets more jitter through (0: a fixed low-pass filter at "
                        "--min-cutoff)")
    p.add_argument("--fps", type=float, default=30.0,
                   help="the keypoints' frame rate, frames per second: the filter's time step (streaming: where "
                        "a line has no \"t\")")
    add_pose_solve(p)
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
            "               --side left: the keypoints are a left hand; meshes mirrored as decode does.\n"
            "  gltf         .glb (default) or .gltf: the personalised rest mesh (the decoder's mesh at\n"
            "               the rest pose: template + identity corrective + the pose corrective there,\n"
            "               zero with pose_input 'relative') with its skin: one node per joint in the bind hierarchy,\n"
            "               inverse bind matrices, 4 weights per vertex; metres (glTF's unit) unless\n"
            "               --scale 1; with --keypoints an animation of those frames. The pose\n"
            "               corrective is not part of a glTF skin, and a glTF skin is LBS (a DQS model's\n"
            "               skin is posed by LBS in viewers). --side left: the skin (mesh, bind\n"
            "               matrices) and animation mirrored, for the frames of a left hand.\n"
            "\nKeypoints: units and handedness as for `dhmlite decode` (--units, --side).\n"
        ),
        formatter_class=formatter,
    )
    e.add_argument("run", metavar="RUN", help="run folder, checkpoint .pt, or hand_model/subject folder")
    e.add_argument("--format", "-f", required=True, choices=("onnx", "torchscript", "obj", "ply", "gltf"))
    e.add_argument("--out", "-o", default=None, metavar="PATH",
                   help="file (onnx, torchscript, gltf) or folder (obj, ply); default hand.onnx, "
                        "hand.torchscript.pt, hand.glb, posed_obj/, posed_ply/")
    e.add_argument("--keypoints", "-k", default=None, metavar="FILE", help="frames to pose (obj, ply, gltf)")
    add_pose_solve(e)
    e.add_argument("--units", choices=("mm", "cm", "m"), default=None,
                   help="units of --keypoints; unset: guessed per frame from the hand's size")
    e.add_argument("--side", choices=("right", "left"), default="right",
                   help="obj, ply, gltf: left: the keypoints are a left hand (mirrored into right-hand space "
                        "for the pose solve) and the meshes, or the glTF's skin and animation, are mirrored "
                        "back; frames of the other hand than --side are refused")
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
