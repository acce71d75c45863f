"""Keypoints from scans alone (`curate keypoints`) against a studio's true joints (not a test).

    python bench/keypoints.py SUBJECT OUT [--left 6] [--limit N]
    python bench/keypoints.py SUBJECT OUT --real [--poses 30]

SUBJECT: a studio subject folder (`dhmlite synth OUT` makes one). Its raw scans go through
`curate keypoints SUBJECT --out OUT` (its own keypoint files are not read; a finished OUT is
reused, a stopped one resumed), and the keypoints are compared with the true joints
(``truth/poses.npz``): the mean and 95th percentile of the per-keypoint distance, per split
and over every frame, next to the studio's own noisy keypoints. Then ``--left`` raw scans are
mirrored (``x -> -x``) into OUT/left/ and run as loose scans (``--independent``): each must
come back as a left hand, its keypoints compared with the mirrored true joints. Prints the
tables, then one JSON line. The machine may be shared: the load average is printed.

``--real``: hands that are not the studio's. Each artist-made rigged hand of
../shared/data/real/templates becomes a DeepHandMesh template of its own (`curate template`'s
glTF path), is posed through ``--poses`` grasps of the studio's library (every grasp: flat,
fist, pinch, power, ...; a random turn of the hand), and each pose is made into a raw scan by
the studio's scanner (a forearm, holes, noise, spikes, fragments: dhmlite.synth.scans). Then
`curate keypoints` runs on those scans with SUBJECT's template (another hand), and the
keypoints are compared with the real hand's own posed joints.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
from machine import cpu_name  # bench/machine.py, beside this script


def errors_against_truth(subject: Path, out: Path) -> dict:
    from dhmlite.io import load_manifest
    from dhmlite.io.keypoints import read_pts
    from dhmlite.rig.hand import KEYPOINT_TO_JOINT

    truth = np.load(subject / "truth" / "poses.npz")
    tj = {str(i): truth["joints"][k][list(KEYPOINT_TO_JOINT)] for k, i in enumerate(truth["ids"])}
    frames = load_manifest(subject)["frames"]
    rows: dict[str, dict] = {}
    for fr in frames:
        fid = fr["id"]
        p = out / f"{fid}.pts"
        if not p.exists() or fid not in tj:
            continue
        hand = json.loads((out / "keypoints_report.json").read_text())["scans"].get(fid, {}).get("hand", "right")
        est, _, conf = read_pts(p, hand=hand)  # in the scan's frame either way
        own, _, _ = read_pts(subject / fr["keypoints"])
        r = rows.setdefault(fr.get("split", "train"), {"est": [], "own": [], "conf": []})
        r["est"].append(np.linalg.norm(est - tj[fid], axis=1))
        r["own"].append(np.linalg.norm(own - tj[fid], axis=1))
        r["conf"].append(conf)
    out_rows = {}
    for split, r in list(rows.items()) + [("all", {k: sum((rows[s][k] for s in rows), []) for k in ("est", "own", "conf")})]:
        e, o, c = np.concatenate(r["est"]), np.concatenate(r["own"]), np.concatenate(r["conf"])
        frame_mean = np.array([x.mean() for x in r["est"]])
        out_rows[split] = {"frames": len(r["est"]), "mean_mm": float(e.mean()), "p95_mm": float(np.percentile(e, 95)),
                           "max_mm": float(e.max()), "worst_frame_mm": float(frame_mean.max()),
                           "frames_over_5mm": int((frame_mean > 5).sum()),
                           "studio_keypoints_mean_mm": float(o.mean()), "studio_keypoints_p95_mm": float(np.percentile(o, 95)),
                           "low_confidence_error_mm": float(e[c < 0.3].mean()) if (c < 0.3).any() else None,
                           "share_low_confidence": float((c < 0.3).mean())}  # fmt: skip
    return out_rows


def left_hands(subject: Path, out: Path, n: int) -> dict:
    from dhmlite.curate.keypoints import keypoints_folder
    from dhmlite.io import load_manifest, load_mesh, save_mesh
    from dhmlite.io.keypoints import read_pts
    from dhmlite.rig.hand import KEYPOINT_TO_JOINT

    frames = [f for f in load_manifest(subject)["frames"] if f.get("scan")]
    pick = frames[:: max(1, len(frames) // n)][:n]
    src = out / "left" / "scans"
    src.mkdir(parents=True, exist_ok=True)
    for fr in pick:
        dst = src / f"{fr['id']}_left.ply"
        if not dst.exists():
            v, f = load_mesh(subject / fr["scan"])
            save_mesh(dst, v * np.array([-1.0, 1.0, 1.0]), f[:, ::-1])  # mirrored, faces kept outward
    rep = keypoints_folder([src], out / "left", subject / "hand_model", independent=True, progress=False)
    truth = np.load(subject / "truth" / "poses.npz")
    ids = [str(i) for i in truth["ids"]]
    errs, hands = [], []
    for fr in pick:
        e = rep["scans"].get(f"{fr['id']}_left", {})
        hands.append(e.get("hand"))
        if e.get("status") != "done" or e.get("hand") != "left":
            continue
        est, _, _ = read_pts(out / "left" / f"{fr['id']}_left.pts", hand="left")
        tj = truth["joints"][ids.index(fr["id"])][list(KEYPOINT_TO_JOINT)] * np.array([-1.0, 1.0, 1.0])
        errs.append(np.linalg.norm(est - tj, axis=1))
    e = np.concatenate(errs) if errs else np.zeros(0)
    return {"scans": len(pick), "found_left": sum(h == "left" for h in hands),
            "mean_mm": float(e.mean()) if len(e) else None, "p95_mm": float(np.percentile(e, 95)) if len(e) else None}  # fmt: skip


def real_hands(subject: Path, out: Path, n_poses: int, seed: int = 0) -> list[dict]:
    import torch

    from dhmlite.curate.keypoints import keypoints_folder
    from dhmlite.curate.spoil import REAL_HANDS
    from dhmlite.curate.template import build_template_files
    from dhmlite.io import load_hand_model, save_mesh
    from dhmlite.io.keypoints import read_pts
    from dhmlite.io.realdata import real_data_dir
    from dhmlite.rig.hand import KEYPOINT_TO_JOINT
    from dhmlite.rig.kinematics import forward_kinematics, pose_mesh
    from dhmlite.synth import poses as P
    from dhmlite.synth.config import ScanConfig
    from dhmlite.synth.scans import make_scan

    root = real_data_dir(Path(__file__).resolve().parents[1])
    rows = []
    for name in REAL_HANDS:
        path = root / "templates" / name if root else None
        if path is None or not path.exists():
            print(f"real hand {name} not found: skipped")
            continue
        work = out / "real" / Path(name).stem
        if not (work / "hand_model").exists():
            build_template_files(path, path, work / "hand_model")
        hand = load_hand_model(work / "hand_model")
        rng = np.random.default_rng(seed)
        names = [list(P.GRASPS)[k % len(P.GRASPS)] for k in range(n_poses)]
        angles, _, _ = P.sample_grasps(rng, n_poses, names)
        R = P.angles_to_rotations(angles).to(torch.float64)
        R = P.with_wrist(R, P.random_rotations(rng, n_poses, 35.0), hand.bind)
        T = hand.tensors(torch.float64)
        verts = pose_mesh(T, R).numpy()
        G = forward_kinematics(R, T["bind"], T["parents"]).numpy()
        truth = {}
        scans = work / "scans"
        scans.mkdir(parents=True, exist_ok=True)
        for k in range(n_poses):
            fid = f"{k:02d}_{names[k]}"
            truth[fid] = G[k, list(KEYPOINT_TO_JOINT), :3, 3]
            dst = scans / f"{fid}.ply"
            if not dst.exists():
                v, f, _ = make_scan(verts[k], hand.faces, G[k, 0], np.random.default_rng(seed + k), ScanConfig())
                save_mesh(dst, v, f)
        t0 = time.time()
        rep = keypoints_folder([scans], work / "keypoints", subject / "hand_model", progress=True,
                               workers=os.cpu_count() or 1)  # fmt: skip
        errs, frame = [], {}
        for fid, tj in truth.items():
            e = rep["scans"].get(fid, {})
            if e.get("status") != "done":
                continue
            kp, _, _ = read_pts(work / "keypoints" / f"{fid}.pts", hand=e["hand"])
            errs.append(np.linalg.norm(kp - tj, axis=1))
            frame[fid] = float(errs[-1].mean())
        e = np.concatenate(errs) if errs else np.zeros(1)
        rows.append({"hand": name, "poses": n_poses, "done": len(errs), "mean_mm": float(e.mean()),
                     "p95_mm": float(np.percentile(e, 95)), "worst_pose": max(frame, key=frame.get) if frame else None,
                     "worst_pose_mm": max(frame.values()) if frame else None, "left": rep["totals"]["left"],
                     "seconds": time.time() - t0})  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("subject", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--left", type=int, default=6, help="mirrored scans for the left-hand check (0: none)")
    ap.add_argument("--limit", type=int, help="only the first N frames")
    ap.add_argument("--real", action="store_true", help="the real rigged hands, posed and scanned")
    ap.add_argument("--poses", type=int, default=30, help="--real: poses per hand")
    args = ap.parse_args()
    from dhmlite import __version__
    from dhmlite.curate.keypoints import keypoints_subject

    if args.real:
        rows = real_hands(args.subject, args.out, args.poses)
        print(f"dhmlite {__version__}, {time.strftime('%Y-%m-%d')}, {cpu_name()}, {os.cpu_count()} cores, "
              f"load average {os.getloadavg()[0]:.1f}")
        print(f"\nreal rigged hands posed and scanned, keypoints with {args.subject}'s template (mm)\n")
        print("| hand | poses | done | found left | mean | p95 | worst pose |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
        for r in rows:
            print(f"| {r['hand']} | {r['poses']} | {r['done']} | {r['left']} | {r['mean_mm']:.2f} | {r['p95_mm']:.2f} | "
                  f"{r['worst_pose']} ({r['worst_pose_mm']:.1f}) |")
        print(json.dumps({"real": rows}))
        return

    t0 = time.time()
    rep = keypoints_subject(args.subject, args.out, limit=args.limit, workers=os.cpu_count() or 1)
    wall = time.time() - t0
    rows = errors_against_truth(args.subject, args.out)
    print(f"dhmlite {__version__}, {time.strftime('%Y-%m-%d')}, {cpu_name()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"\nkeypoints from {args.subject}'s raw scans against its true joints (mm)\n")
    print("| split | frames | mean | p95 | worst frame | frames > 5 mm | studio keypoints mean / p95 |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for split, r in rows.items():
        print(f"| {split} | {r['frames']} | {r['mean_mm']:.2f} | {r['p95_mm']:.2f} | {r['worst_frame_mm']:.2f} | "
              f"{r['frames_over_5mm']} | {r['studio_keypoints_mean_mm']:.2f} / {r['studio_keypoints_p95_mm']:.2f} |")
    t = rep.get("totals", {})
    secs = [e["seconds"] for e in rep["scans"].values() if e.get("status") == "done"]
    print(f"\n{t.get('done')} of {t.get('scans')} scans done, {t.get('failed')} failed, {t.get('left')} found left; "
          f"per scan median {np.median(secs):.1f} s, 90th percentile {np.percentile(secs, 90):.1f} s "
          f"(this run's wall time {wall:.0f} s)")
    left = left_hands(args.subject, args.out, args.left) if args.left else None
    if left:
        print(f"\nmirrored scans: {left['found_left']} of {left['scans']} found left; keypoints against the "
              f"mirrored true joints: mean {left['mean_mm']:.2f} mm, p95 {left['p95_mm']:.2f} mm")
    print(json.dumps({"rows": rows, "totals": t, "seconds_median": float(np.median(secs)), "left": left}))


if __name__ == "__main__":
    main()
