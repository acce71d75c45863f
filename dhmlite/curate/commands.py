"""``dhmlite curate``: clean scans, select the pose subset, build a template (and, from
``dhmlite.render``, the depth view bank). Argument parsing only; the work is in
:mod:`dhmlite.curate.clean`, :mod:`dhmlite.curate.select`, :mod:`dhmlite.curate.template`."""

from __future__ import annotations

from pathlib import Path


def register(sub, formatter):
    p = sub.add_parser(
        "curate",
        help="stage 1: clean scans, select the training poses, build a template, render views",
        description="Stage 1, curation: everything between raw scans and training.\n\n"
        "  curate keypoints SUBJECT        keypoints from the scans alone (no motion capture)\n"
        "  curate clean SUBJECT            clean scans/raw/* into scans/clean/*\n"
        "  curate select SUBJECT --n 24    pick the poses that best cover the library\n"
        "  curate template SCAN KEYPOINTS --out DIR   a rigged template from a rest scan\n"
        "  curate render SUBJECT           the ground-truth depth view bank\n\n"
        "`curate X` (the console script) is the same as `dhmlite curate X`.",
        formatter_class=formatter,
    )
    csub = p.add_subparsers(dest="curate_command", metavar="STEP", title="steps")
    _register_keypoints(csub, formatter)
    _register_clean(csub, formatter)
    _register_select(csub, formatter)
    _register_template(csub, formatter)
    try:
        from dhmlite.render.commands import register_curate_render
    except ModuleNotFoundError as e:
        if e.name != "dhmlite.render.commands":
            raise
    else:
        register_curate_render(csub, formatter)
    p.set_defaults(func=lambda args: (p.print_help(), 0)[1])


# ---------------------------------------------------------------- keypoints
def _register_keypoints(csub, formatter):
    p = csub.add_parser(
        "keypoints",
        help="the 21 keypoints of each scan, from the scan alone",
        description="Keypoints from scans, for a subject scanned without motion capture: the\n"
        "rigged template is placed on each raw scan (which way it points, left or right hand,\n"
        "how each digit bends), registered to it with its bone lengths and palm width free,\n"
        "and its joints are written as DeepHandMesh .pts files (the score column is each\n"
        "keypoint's confidence; a left hand goes in rows 21-41). Then each bone's length and\n"
        "the palm's width are the medians over the scans, and every scan is registered again\n"
        "with that one skeleton.\n\n"
        "  curate keypoints SUBJECT                     SUBJECT/keypoints/<id>.pts\n"
        "  curate keypoints SUBJECT --out DIR           elsewhere (a subject's own keypoints stay)\n"
        "  curate keypoints SCAN... --out DIR --hand-model HAND_MODEL_DIR\n\n"
        "keypoints_report.json says per scan: the hand, the fit (mm), per-digit distances,\n"
        "iterations, seconds, warnings, or why it failed. A stopped run resumes from it.\n"
        "Scans run side by side, one per core (--workers): on 2 cores, 3.7 s a scan of 45k\n"
        "vertices on an AVX-512 AMD EPYC (one scan alone 5.5 s), 7.5 to 8.5 s on an AVX2 one.",
        formatter_class=formatter,
    )
    p.add_argument("inputs", nargs="+", type=Path, metavar="SUBJECT|SCAN", help="a subject folder, or scan files")
    p.add_argument("--out", type=Path, help="output folder (required for loose scan files)")
    p.add_argument("--hand-model", type=Path, help="loose scans: the template's hand_model/ folder")
    p.add_argument("--independent", action="store_true",
                   help="scans of different people: no shared skeleton (each scan's own bone lengths)")
    p.add_argument("--force", action="store_true", help="start again (and replace existing keypoint files)")
    p.add_argument("--limit", type=int, help="only the first N frames of a subject (a quick look)")
    p.add_argument("--workers", type=int, default=None,
                   help="scans fitted side by side, each in a process on one core (default: the CPU cores; "
                        "1: one at a time, on every core); the keypoints do not depend on it")  # fmt: skip
    p.set_defaults(func=run_keypoints)


def run_keypoints(args) -> int:
    import os
    import time

    from dhmlite.checks import check_positive_int
    from dhmlite.curate.keypoints import keypoints_folder, keypoints_subject
    from dhmlite.errors import InputError

    quiet = getattr(args, "quiet", False)
    t0 = time.perf_counter()
    if args.workers is None:
        workers = os.cpu_count() or 1
    else:
        workers = check_positive_int(args.workers, "--workers")
    if len(args.inputs) == 1 and args.inputs[0].is_dir() and (args.inputs[0] / "hand_model").is_dir():
        report = keypoints_subject(args.inputs[0], args.out, args.independent, args.force, not quiet, args.limit,
                                   workers=workers)  # fmt: skip
    else:
        if args.out is None or args.hand_model is None:
            raise InputError("loose scan files need --out DIR and --hand-model HAND_MODEL_DIR", "inputs")
        report = keypoints_folder(args.inputs, args.out, args.hand_model, args.independent, args.force, not quiet,
                                  workers=workers)  # fmt: skip
    t = report.get("totals", {"scans": len(report["scans"]), "done": 0, "failed": len(report["scans"])})
    print(f"keypoints for {t['done']} of {t['scans']} scan(s) ({t.get('left', 0)} left hands, "
          f"{t.get('with_warnings', 0)} with warnings); median fit {t.get('fit_mm_median') or float('nan'):.2f} mm, "
          f"{t.get('seconds_median') or float('nan'):.1f} s a scan (median), {time.perf_counter() - t0:.0f} s in all "
          f"on {workers} worker(s); report: {report.get('path')}")  # fmt: skip
    if t["failed"]:
        failed = [k for k, e in report["scans"].items() if e.get("status") == "failed"]
        print(f"{t['failed']} scan(s) failed (first: {failed[0]}: {report['scans'][failed[0]]['error']})")
        return 1
    return 0


# -------------------------------------------------------------------- clean
def _register_clean(csub, formatter):
    p = csub.add_parser(
        "clean",
        help="clean raw scans: fragments, spikes, bad faces, small holes",
        description="Clean raw scans, never touching them.\n\n"
        "  curate clean SUBJECT            scans/raw/<id>.* -> scans/clean/<id>.ply and\n"
        "                                  SUBJECT/clean_report.json\n"
        "  curate clean SCAN... --out DIR  loose scan files -> DIR/<name>.ply, DIR/clean_report.json\n\n"
        "Per scan: duplicate and degenerate faces, floating fragments (components far smaller\n"
        "than the hand, hand and forearm kept), spikes (moved back onto their neighbours'\n"
        "plane, never deleted), non-manifold edges and vertices; small holes filled; optional\n"
        "Taubin smoothing and quadric decimation. Scans must be in millimetres (a scan in\n"
        "metres or centimetres is refused). Scans already cleaned are skipped unless --force.",
        formatter_class=formatter,
    )
    p.add_argument("inputs", nargs="+", type=Path, metavar="SUBJECT|SCAN",
                   help="a subject folder, or scan files with --out")  # fmt: skip
    p.add_argument("--out", type=Path, help="output folder for loose scan files")
    p.add_argument("--workers", type=int, default=0, help="parallel processes (0: one per CPU)")
    p.add_argument("--force", action="store_true", help="clean again scans already cleaned")
    p.add_argument("--config", type=Path, help="TOML file of CleanSettings fields")
    p.add_argument("--max-hole", type=float, help="largest hole perimeter to fill, mm")
    p.add_argument("--smooth", type=int, help="Taubin smoothing steps (0: none)")
    p.add_argument("--target-faces", type=int, help="decimate to this many faces (0: keep)")
    p.set_defaults(func=run_clean)


def run_clean(args) -> int:
    from dhmlite.curate.clean import CleanSettings, clean_folder, clean_subject

    settings = CleanSettings.load(args.config)
    overrides = {"max_hole_perimeter": args.max_hole, "smooth_steps": args.smooth,
                 "target_faces": args.target_faces}  # fmt: skip
    settings = settings.replace(**{k: v for k, v in overrides.items() if v is not None})
    quiet = getattr(args, "quiet", False)
    if args.out is None:
        if len(args.inputs) != 1 or not args.inputs[0].is_dir():
            from dhmlite.errors import InputError

            raise InputError("give one subject folder, or scan files with --out DIR", "inputs")
        report = clean_subject(args.inputs[0], settings, workers=args.workers, force=args.force,
                               quiet=quiet)  # fmt: skip
    else:
        report = clean_folder(args.inputs, args.out, settings, workers=args.workers,
                              force=args.force, quiet=quiet)  # fmt: skip
    t = report["totals"]
    print(f"cleaned {t['cleaned']} scan(s), skipped {t['skipped']} already clean; removed "
          f"{t['fragments_removed']} fragments, {t['outlier_verts_removed']} outlier vertices, "
          f"{t['duplicate_faces_removed'] + t['degenerate_faces_removed']} bad faces "
          f"({sum(t['area_removed_mm2'].values()):.0f} mm^2 in all); moved {t['spike_verts_moved']} spike "
          f"vertices back; filled {t['holes_filled']} holes ({t['hole_area_filled_mm2']:.0f} mm^2); "
          f"report: {report['path']}")  # fmt: skip
    return 0


# ------------------------------------------------------------------- select
def _register_select(csub, formatter):
    p = csub.add_parser(
        "select",
        help="pick the N training poses that best cover the pose library",
        description="Select N frames of a subject's training split whose poses cover its\n"
        "pose library best, and write SUBJECT/selection.json.\n\n"
        "Poses come from the keypoints (model.keypoints_to_pose); the distance between two\n"
        "poses is the per-joint geodesic rotation angle weighted by each joint's lever arm (mm\n"
        "of bone it moves). fps: farthest-point sampling; ransac: many randomised subsets\n"
        "refined by swaps, fps's among them, the best kept. The coverage (mean and max\n"
        "distance from every pose to its nearest selected one, per-joint range-of-motion\n"
        "coverage) is printed beside random subsets of the same size.",
        formatter_class=formatter,
    )
    p.add_argument("subject", type=Path, help="subject folder")
    p.add_argument("--n", type=int, default=24, help="how many poses")
    p.add_argument("--method", choices=("fps", "ransac"), default="ransac", help="search method")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--grasp-weight", type=float, default=0.0,
                   help="extra weight of grasping (flexed) poses in the coverage")  # fmt: skip
    p.add_argument("--candidates", type=int, default=16, help="ransac: candidate subsets")
    p.add_argument("--poses", choices=("keypoints", "truth"), default="keypoints",
                   help="pose source: the keypoints, or truth/poses.npz (studio subjects only)")  # fmt: skip
    p.add_argument("--out", type=Path, help="where to write (default SUBJECT/selection.json)")
    p.set_defaults(func=run_select)


def run_select(args) -> int:
    from dhmlite.curate.select import SelectSettings
    from dhmlite.curate.selection import select_subject

    settings = SelectSettings(n=args.n, method=args.method, seed=args.seed,
                              grasp_weight=args.grasp_weight, candidates=args.candidates)  # fmt: skip
    result = select_subject(args.subject, settings, out=args.out, pose_source=args.poses,
                            quiet=getattr(args, "quiet", False))  # fmt: skip
    sc, rb = result["scores"], result["random_baseline"]
    print(f"selected {result['n']} of {result['library_size']} poses ({result['method']}, seed "
          f"{result['seed']}) in {result['seconds']:.2f} s -> {result['path']}")
    print(f"{'':16s}{'selected':>10s}{'random (mean of ' + str(rb['draws']) + ')':>26s}")
    for key, unit in (("mean", "mm"), ("max", "mm"), ("rom_coverage", "")):
        print(f"  {key + (' ' + unit if unit else ''):14s}{sc[key]:10.3f}{rb[key]:16.3f} +- {rb[key + '_std']:.3f}")
    return 0


# ----------------------------------------------------------------- template
def _register_template(csub, formatter):
    p = csub.add_parser(
        "template",
        help="a rigged DeepHandMesh template from a rest-pose scan and its keypoints",
        description="Build a rigged template (DeepHandMesh hand_model/ layout) from a rest-pose\n"
        "scan of the user's own hand and its 21 keypoints: clean, make watertight, remesh\n"
        "isotropically to about --verts vertices, place the 22-joint skeleton (b_r_thumb0\n"
        "between the wrist and the thumb CMC), compute skinning weights, write DIR.\n\n"
        "KEYPOINTS: a keypoint file (.pts/.npy/.npz/.json), or a skinned glTF (.gltf/.glb)\n"
        "whose OpenXR/WebXR joints are used as keypoints. Inputs in metres or centimetres are\n"
        "converted to mm with a warning.",
        formatter_class=formatter,
    )
    p.add_argument("scan", type=Path, help="rest-pose scan (.ply/.obj/.off/.stl/.glb/.gltf)")
    p.add_argument("keypoints", type=Path, help="its keypoints, or a skinned glTF")
    p.add_argument("--out", type=Path, required=True, help="output hand_model/ folder")
    p.add_argument("--verts", type=int, default=12500, help="target vertex count")
    p.add_argument("--force", action="store_true", help="replace DIR if it exists")
    p.set_defaults(func=run_template)


def run_template(args) -> int:
    from dhmlite.curate.template import TemplateSettings, build_template_files

    settings = TemplateSettings(target_verts=args.verts)
    info = build_template_files(args.scan, args.keypoints, args.out, settings, force=args.force,
                                quiet=getattr(args, "quiet", False))  # fmt: skip
    print(f"template: {info['verts']} vertices, {info['faces']} faces, watertight "
          f"{info['watertight']}, {info['joints']} joints -> {args.out}")
    return 0


__all__ = ["register", "run_clean", "run_select", "run_template"]
