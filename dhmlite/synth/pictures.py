"""Small pictures of meshes without a display: Open3D raycasting (Embree), Lambert shading.

``shade`` renders one mesh from one orthographic view; the figure helpers lay several out
with matplotlib for the README (template, raw-scan grid, pose library overview).
"""

from __future__ import annotations

import numpy as np

from dhmlite.io import load_hand_model, load_mesh, load_subject
from dhmlite.io.atomic import atomic_path


def look_rotation(direction, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``(3, 3)`` camera-to-world rotation looking along ``direction`` (OpenCV: x right,
    y down, z forward)."""
    f = np.asarray(direction, dtype=np.float64)
    f = f / np.linalg.norm(f)
    up = np.asarray(up, dtype=np.float64)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-6:
        r = np.cross(f, [0.0, 1.0, 0.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    return np.stack([r, d, f], axis=1)


def shade(verts, faces, direction, up=(0.0, 0.0, 1.0), size: int = 320, pad: float = 0.06,
          color=(0.86, 0.68, 0.58), extent: float | None = None, centre=None,
          colors: np.ndarray | None = None) -> np.ndarray:
    """``(size, size, 4)`` float RGBA image of a mesh seen along ``direction`` (orthographic).

    ``colors (V, 3)`` optional per-vertex colours (interpolated), else one ``color``.
    Background white (alpha 0); the light comes from the camera, slightly from above."""
    import open3d as o3d

    verts = np.asarray(verts, dtype=np.float32)
    R = look_rotation(direction, up)
    centre = verts.mean(0) if centre is None else np.asarray(centre)
    local = (verts - centre) @ R
    if extent is None:
        extent = np.abs(local[:, :2]).max() * (1 + pad)
    u = (np.arange(size) + 0.5) / size * 2 - 1
    gx, gy = np.meshgrid(u * extent, u * extent)
    depth0 = local[:, 2].min() - 10
    origins = centre + gx[..., None] * R[:, 0] + gy[..., None] * R[:, 1] + depth0 * R[:, 2]
    dirs = np.broadcast_to(R[:, 2], origins.shape)
    rays = np.concatenate([origins, dirs], -1).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    n = hit["primitive_normals"].numpy()
    mask = np.isfinite(t)
    light = -(R[:, 2] - 0.5 * R[:, 1] + 0.3 * R[:, 0])
    light /= np.linalg.norm(light)
    lam = np.abs((n * light).sum(-1))
    img = np.zeros((size, size, 4))
    if colors is None:
        base = np.broadcast_to(np.asarray(color, dtype=np.float64), (size, size, 3))
    else:
        ids = hit["primitive_ids"].numpy().astype(np.int64)
        ids[~mask] = 0
        uv = hit["primitive_uvs"].numpy()
        f = np.asarray(faces)[ids]
        c = np.asarray(colors, dtype=np.float64)
        base = (c[f[..., 0]] * (1 - uv[..., :1] - uv[..., 1:]) + c[f[..., 1]] * uv[..., :1]
                + c[f[..., 2]] * uv[..., 1:])
    img[..., :3] = base * (0.25 + 0.75 * lam[..., None])
    img[..., 3] = mask
    img[~mask, :3] = 1.0
    return img


# ----------------------------------------------------------------- README figures
DORSAL = ((0.0, 0.0, -1.0), (0.0, 1.0, 0.0))  # template frame: look at the back of the hand
PALMAR = ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0))
SIDE = ((-1.0, 0.0, 0.0), (0.0, 0.0, 1.0))


def _save(fig, path, dpi=80):
    from pathlib import Path

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", pad_inches=0.05)


def template_figure(hand, path) -> None:
    """The template from the back, the palm and the side, and its skinning weights."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(3)
    palette = rng.uniform(0.25, 1.0, size=(hand.n_joints, 3))
    wcol = hand.weights @ palette
    panels = [("back", DORSAL, None), ("palm", PALMAR, None), ("side", SIDE, None),
              ("skinning weights", PALMAR, wcol)]
    fig, axes = plt.subplots(1, 4, figsize=(12, 3.9))
    for ax, (title, (d, u), col) in zip(axes, panels, strict=True):
        ax.imshow(shade(hand.verts, hand.faces, d, u, size=360, colors=col))
        ax.set_title(title, fontsize=10)
        ax.axis("off")
    fig.suptitle(f"studio template: {hand.n_verts} vertices, {len(hand.faces)} faces, 22 joints", fontsize=11)
    _save(fig, path)
    plt.close(fig)


def scan_grid_figure(subject_folder, path, n: int = 12, cols: int = 6) -> None:
    """A grid of raw scans (hand + forearm, noise, holes, fragments) of a studio folder."""
    import json
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(subject_folder)
    subject = load_subject(folder)
    stats = json.loads((folder / "truth" / "scans.json").read_text())
    z = np.load(folder / "truth" / "poses.npz")
    index = {str(i): k for k, i in enumerate(z["ids"])}
    bind0 = subject.hand.bind[0, :3, :3]
    frames = subject.split("train")
    pick = [frames[i] for i in np.linspace(0, len(frames) - 1, n).round().astype(int)]
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(2.1 * cols, 2.6 * rows))
    for ax, fr in zip(axes.flat, pick, strict=False):
        v, f = load_mesh(fr.scan)
        st = stats[fr.id]
        Rw = bind0 @ z["rotations"][index[fr.id], 0]  # the posed wrist frame
        ax.imshow(shade(v, f, Rw[:, 1] + 0.4 * Rw[:, 2], -Rw[:, 0], size=260))  # from the back
        ax.set_title(f"{fr.sequence}\n{len(f)} faces, {st['hole_fraction'] * 100:.0f}% holes", fontsize=7)
        ax.axis("off")
    for ax in list(axes.flat)[len(pick):]:
        ax.axis("off")
    fig.suptitle("raw scans: hand + forearm, marching cubes, noise, holes, fragments, spikes", fontsize=10)
    _save(fig, path)
    plt.close(fig)


def pose_library_figure(subject_folder, path, cols: int = 7) -> None:
    """One truth mesh per grasp of the training library, seen from a fixed view of the
    hand (the wrist's rotation undone)."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(subject_folder)
    subject = load_subject(folder)
    z = np.load(folder / "truth" / "poses.npz")
    index = {str(i): k for k, i in enumerate(z["ids"])}
    first = {}
    for fr in subject.split("train"):
        first.setdefault(fr.sequence, fr)
    names = list(first)
    rows = (len(names) + cols - 1) // cols
    bind0 = subject.hand.bind[0, :3, :3]
    fig, axes = plt.subplots(rows, cols, figsize=(1.9 * cols, 2.2 * rows))
    for ax, name in zip(axes.flat, names, strict=False):
        fr = first[name]
        k = index[fr.id]
        v, f = load_mesh(fr.truth)
        W = bind0 @ z["rotations"][k, 0] @ bind0.T  # the hand's global turn
        v = (v - z["root"][k]) @ W  # undo it: every pose in the template's frame
        ax.imshow(shade(v, f, (0.6, -0.1, -0.8), (0.0, 1.0, 0.0), size=220))  # back, thumb side
        ax.set_title(name, fontsize=8)
        ax.axis("off")
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    n = len(subject.split("train"))
    fig.suptitle(f"pose library: {len(names)} grasps ({n} training poses drawn around them)", fontsize=10)
    _save(fig, path)
    plt.close(fig)


def write_figures(subject_folder, out_dir) -> list:
    """The three README pictures of a studio folder: ``studio_template.png``,
    ``studio_scans.png``, ``studio_poses.png`` under ``out_dir``."""
    from pathlib import Path

    out = Path(out_dir)
    paths = [out / "studio_template.png", out / "studio_scans.png", out / "studio_poses.png"]
    template_figure(load_hand_model(Path(subject_folder) / "hand_model"), paths[0])
    scan_grid_figure(subject_folder, paths[1])
    pose_library_figure(subject_folder, paths[2])
    return paths


if __name__ == "__main__":
    import sys

    for p in write_figures(sys.argv[1], sys.argv[2]):
        print(p)
