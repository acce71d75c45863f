"""``curate render``: the command line of :func:`dhmlite.render.subject.render_subject`."""

from __future__ import annotations

import json
from pathlib import Path

from dhmlite.errors import InputError
from dhmlite.render.cameras import Framing


def register_curate_render(csub, formatter_class) -> None:
    """Add ``render`` to the ``curate`` command group (called by dhmlite.curate.commands)."""
    p = csub.add_parser(
        "render",
        help="the ground-truth depth view bank (views/<id>.npz) by Open3D ray casting",
        description=(
            "Render the depth view bank of a subject: per frame, --views seeded random views on\n"
            "a sphere around the hand plus the 4 fixed evaluation views (top, bottom, left,\n"
            "right), perspective cameras framed on the frame's keypoints so the hand fills the\n"
            "image, depth as camera-space z in mm (0 = background), stored compressed with the\n"
            "cameras in SUBJECT/views/<id>.npz (format: dhmlite.render.viewbank).\n\n"
            "Frames: those of --frames (a selection.json), else SUBJECT/selection.json if present,\n"
            "else all; plus the held-out frames, splits val and test (training validates and\n"
            "evaluation scores on their fixed views) unless --no-test. Mesh: scans/clean/<id>.ply\n"
            "when present, else the raw scan.\n"
            "Frames already rendered are skipped unless --force.\n\n"
            "example:\n  curate render studio --views 60 --size 256"
        ),
        formatter_class=formatter_class,
    )
    p.add_argument("subject", type=Path, help="subject folder (manifest.json)")
    p.add_argument("--views", type=int, default=60, help="random views per frame (plus 4 fixed)")
    p.add_argument("--size", type=int, default=256, help="image side, pixels")
    p.add_argument("--frames", type=Path, default=None, help="selection.json naming the frames")
    p.add_argument("--seed", type=int, default=0, help="base seed of the random views")
    p.add_argument("--distance", type=float, default=Framing.distance, help="camera distance, mm")
    p.add_argument("--no-test", action="store_true", help="do not add the held-out (val and test split) frames")
    p.add_argument("--force", action="store_true", help="re-render frames that already have views")
    p.set_defaults(func=run_render)


def run_render(args) -> int:
    from dhmlite.render.subject import RenderSettings, render_subject

    if args.views < 0:
        raise InputError(f"expected an integer >= 0, got {args.views}", "--views")
    if args.size < 8:
        raise InputError(f"expected an integer >= 8, got {args.size}", "--size")
    settings = RenderSettings(views=args.views, size=args.size, seed=args.seed,
                              framing=Framing(distance=args.distance))  # fmt: skip
    quiet = getattr(args, "quiet", False)
    summary = render_subject(args.subject, settings, args.frames, not args.no_test, args.force,
                             progress=not quiet)  # fmt: skip
    print(json.dumps(summary))
    return 0
