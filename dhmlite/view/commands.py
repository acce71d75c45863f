"""``dhmlite view``: argument parsing and the calls; the work is in :mod:`dhmlite.view.scene`
and :mod:`dhmlite.view.browser`. viser and torch are imported when the command runs, so
``--help`` stays fast.
"""

from __future__ import annotations

import sys
import time

PROG = "dhmlite view"


def _viser():
    try:
        import viser  # noqa: F401
    except ImportError:
        from dhmlite.errors import InputError

        raise InputError("the viewer needs viser: pip install 'dhmlite[view]' (or pip install viser)",
                         "view") from None  # fmt: skip


def run_view(args) -> int:
    _viser()
    import torch

    from dhmlite.errors import InputError
    from dhmlite.model.decoder import lbs_baseline
    from dhmlite.runtime.fast import FastDecoder
    from dhmlite.runtime.stream import StreamDecoder, decode_frames, load_model, read_frames
    from dhmlite.view import browser
    from dhmlite.view.scene import HandScene, feed_lines

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.screenshot and (args.keypoints == "-"):
        raise InputError("--screenshot takes a frame of a keypoint file, not of a stream", "--screenshot")
    if args.subject and not args.keypoints:
        from pathlib import Path

        args.keypoints = str(Path(args.subject) / "keypoints")  # its frames, in name order
    decoder = load_model(args.path)
    fast = FastDecoder.from_decoder(decoder, pose_solve=args.pose_solve)
    baseline = None  # a trained model: the template by skinning alone beside it, toggled
    if decoder.spec.correctives != "none":
        baseline = FastDecoder.from_decoder(lbs_baseline(decoder), pose_solve=args.pose_solve)
    frames = lbs = None
    if args.keypoints and args.keypoints != "-":
        kp, valid, names = read_frames(args.keypoints, args.units)

        def on_error(i, msg):
            print(f"{PROG}: frame {i} ({names[i]}): {msg}", file=sys.stderr, flush=True)

        verts = decode_frames(fast, kp, valid, side=args.side, on_error=on_error, where=args.keypoints)
        lbs = None if baseline is None else decode_frames(baseline, kp, valid, side=args.side)
        frames = (verts, kp, names)
        if args.frame is not None and not 0 <= args.frame < len(verts):
            raise InputError(f"expected a frame in 0..{len(verts) - 1}, got {args.frame}", "--frame")
    scene = HandScene(fast, host=args.host, port=args.port, side=args.side, opacity=args.opacity,
                      baseline=baseline)  # fmt: skip
    url = f"http://{'127.0.0.1' if args.host in ('0.0.0.0', '::') else args.host}:{scene.server.get_port()}/"
    try:
        slider = scene.add_player(*frames, fps=args.fps, lbs=lbs) if frames is not None else None
        if args.screenshot:
            if slider is not None and args.frame:
                slider.value = args.frame
            size = tuple(args.size)
            with browser.HeadlessBrowser(url, (size[0] + 400, size[1] + 100)):  # room for the panel
                client = browser.wait_for_client(scene.server)
                img = browser.render(client, size, scene.camera_pose(aspect=size[0] / size[1]))
            out = browser.save_png(img, args.screenshot)
            print(f"wrote {out} ({size[0]}x{size[1]}, {browser.covered_share(img):.1%} of the pixels the hand's)")
            return 0
        print(f"{PROG}: {fast.n_verts} vertices; open {url} (Ctrl-C to stop)", file=sys.stderr, flush=True)
        if args.keypoints == "-":
            stream = StreamDecoder(fast, "jsonl", args.side)
            shown = feed_lines(stream, scene, sys.stdin, PROG)
            print(f"{PROG}: end of stream: {shown} frame(s) shown, {len(scene.errors)} bad; still serving",
                  file=sys.stderr, flush=True)  # fmt: skip
        while True:
            time.sleep(3600)
    finally:
        scene.stop()


def register(sub, formatter):
    from dhmlite.runtime.commands import add_pose_solve

    p = sub.add_parser(
        "view",
        help="look at the hand in a browser: a keypoint file frame by frame, or live from stdin",
        description=(
            "A local web viewer (viser; pip install 'dhmlite[view]'): the hand mesh posed by the\n"
            "fast decoder, with its skeleton (the keypoints, bones as in the rig), served on\n"
            "127.0.0.1 only unless --host says otherwise.\n\n"
            "PATH: a run folder written by `train`, a checkpoint .pt, or a hand_model/ or subject\n"
            "folder (then the template posed by skinning alone, as `dhmlite decode` does). A trained\n"
            "model's page can overlay the template by skinning alone (LBS, no correctives), toggled.\n\n"
            "--keypoints FILE: decode every frame (formats as for `dhmlite decode`), then a frame\n"
            "slider and play/pause at --fps. --keypoints -: live, one JSON frame per line on stdin\n"
            "(the stream of `dhmlite decode --keypoints -`); a bad line is reported on stderr and\n"
            "in the page and the viewer keeps going. No --keypoints: the rest pose.\n\n"
            "--screenshot OUT.png [--frame N]: open the page in headless Chromium, render frame N\n"
            "there (viser's client.get_render), write OUT.png and exit. In the page, the screenshot\n"
            "button downloads a PNG of the current view.\n\n"
            "example:  producer | dhmlite view RUN --keypoints -"
        ),
        formatter_class=formatter,
    )
    p.add_argument("path", metavar="PATH", help="run folder, checkpoint .pt, or hand_model/subject folder")
    p.add_argument("--keypoints", "-k", default=None, metavar="FILE|-", help="keypoint frames, or - for stdin")
    p.add_argument("--subject", default=None, metavar="SUBJECT",
                   help="a subject folder (what `curate` reads): step through its keypoint frames "
                        "(SUBJECT/keypoints/*.pts, in name order) unless --keypoints is given")
    p.add_argument("--port", type=int, default=8080, help="HTTP/websocket port (viser picks the next free one "
                                                         "when it is taken)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (0.0.0.0: every interface)")
    p.add_argument("--fps", type=float, default=30.0, help="play rate of a keypoint file")
    p.add_argument("--side", choices=("right", "left"), default="right", help="as for `dhmlite decode`")
    add_pose_solve(p)
    p.add_argument("--units", choices=("mm", "cm", "m"), default=None, help="as for `dhmlite decode`")
    p.add_argument("--opacity", type=float, default=1.0,
                   help="the mesh's opacity at start (below 1 the skeleton shows through; a slider in the page)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--screenshot", default=None, metavar="OUT.png", help="render one frame headless and exit")
    p.add_argument("--frame", type=int, default=None, help="--screenshot: the frame of --keypoints (default 0)")
    p.add_argument("--size", type=int, nargs=2, default=(800, 600), metavar=("W", "H"),
                   help="--screenshot: image size in pixels")
    p.set_defaults(func=run_view)
