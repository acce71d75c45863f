"""Small subject folders for tests, built in a second (no studio run)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def mini_subject(folder: Path, n: int = 200, seed: int = 0, scans: dict | None = None) -> Path:
    """A subject with the studio's template skeleton (as a stick mesh) and ``n`` training
    frames of studio grasp poses posed by forward kinematics, keypoints with 2 mm noise.
    ``scans``: optional ``{frame index: (verts, faces)}`` written as raw scans."""
    import torch

    from dhmlite.io import save_hand_model, save_keypoints, save_manifest, save_mesh
    from dhmlite.rig.hand import JOINT_NAMES, KEYPOINT_TO_JOINT, PARENTS, HandModel
    from dhmlite.rig.kinematics import forward_kinematics
    from dhmlite.synth import poses as P
    from dhmlite.synth.skeleton import template_bind

    folder = Path(folder)
    bind = template_bind()
    joints = bind[:, :3, 3]
    faces = np.array([[j, PARENTS[j], (j + 1) % 22] for j in range(1, 22)])
    hand = HandModel(joints, faces, list(JOINT_NAMES), np.asarray(PARENTS), bind, np.eye(22))
    save_hand_model(hand, folder / "hand_model")
    rng = np.random.default_rng(seed)
    angles, grasp, names = P.sample_grasps(rng, n)
    R = P.angles_to_rotations(angles).to(torch.float64)
    G = forward_kinematics(R, torch.as_tensor(bind), torch.as_tensor(hand.parents)).numpy()
    frames = []
    for i in range(n):
        fid = f"train_{i:04d}"
        kp = G[i, list(KEYPOINT_TO_JOINT), :3, 3] + rng.normal(0, 2.0, (21, 3))
        save_keypoints(folder / "keypoints" / f"{fid}.pts", kp)
        scan = None
        if scans and i in scans:
            scan = f"scans/raw/{fid}.ply"
            save_mesh(folder / scan, *scans[i])
        frames.append({"id": fid, "sequence": names[grasp[i]], "split": "train",
                       "keypoints": f"keypoints/{fid}.pts", "scan": scan, "truth": None})  # fmt: skip
    save_manifest(folder, frames, name="mini")
    return folder
