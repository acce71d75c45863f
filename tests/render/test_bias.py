"""The first-hit depth bias (dhmlite.render.bias): closed-form cases with a plane, whose
depth along every ray of a frontal camera moves by exactly its shift."""

from __future__ import annotations

import numpy as np
import pytest

from dhmlite.errors import InputError
from dhmlite.render import frame_cameras, raycast_depth
from dhmlite.render.bias import depth_bias


def _plane(z: float, n: int = 60, noise: float = 0.0, seed: int = 0):
    """A 60 x 60 mm grid at height ``z`` (faces towards +z), vertex heights jittered by
    ``noise`` mm."""
    g = np.linspace(-30, 30, n)
    x, y = np.meshgrid(g, g)
    h = z + np.random.default_rng(seed).normal(0, noise, x.shape) if noise else np.full(x.shape, z)
    verts = np.stack([x, y, h], -1).reshape(-1, 3)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return verts, faces


def _camera_above():
    verts, _ = _plane(0.0)
    return frame_cameras(verts, np.array([[0.0, 0.0, 1.0]]), 48, 48, up=np.array([0, 1.0, 0]))


def test_a_plane_moved_towards_the_camera_is_its_shift_in_front():
    cams = _camera_above()
    truth = raycast_depth(*_plane(0.0), cams)
    near = raycast_depth(*_plane(0.4), cams)  # 0.4 mm towards the camera (it looks down -z)
    b = depth_bias(near, truth)
    assert b["mean"] == pytest.approx(-0.4, abs=1e-4) and b["median"] == pytest.approx(-0.4, abs=1e-4)
    assert b["pixels"] == b["both_hit"] > 500
    assert depth_bias(truth, truth)["mean"] == pytest.approx(0.0, abs=1e-6)
    far = depth_bias(raycast_depth(*_plane(-5.0), cams), truth)  # beyond the window: left out
    assert far["pixels"] == 0 and far["mean"] is None


def test_zero_mean_noise_seen_frontally_is_no_bias():
    """Heights jittered by 0.5 mm about z = 0, seen by a frontal camera: a height field
    meets each ray once, so the differences are the noise, of mean near zero."""
    cams = _camera_above()
    truth = raycast_depth(*_plane(0.0), cams)
    b = depth_bias(raycast_depth(*_plane(0.0, noise=0.5), cams), truth)
    assert abs(b["mean"]) < 0.05 and 0.2 < b["mean_abs"] < 0.6
    with pytest.raises(InputError):
        depth_bias(truth, truth[:, :10])


def test_a_view_bank_rendered_from_the_truth_has_no_bias(tmp_path):
    """The toy subject's banks are the true meshes' own depth: a bias of exactly 0 on every
    frame; its truth moved 0.3 mm along +z is seen from each camera at the shift's
    component along the view axis, on average in front or behind."""
    from dhmlite.io import load_mesh, load_subject, save_mesh
    from dhmlite.render.bias import view_bank_bias
    from tests.model.test_train_subject import make_subject

    root = make_subject(tmp_path / "toy", n_train=3, n_test=2)
    r = view_bank_bias(root)
    assert r["frames"] == 5 and r["pixels"] > 1000 and r["mean"] == 0.0 and r["mean_abs"] == 0.0
    assert set(r["per_frame"]) == {f.id for f in load_subject(root).frames}
    f = load_subject(root).split("test")[0]
    v, faces = load_mesh(f.truth)
    save_mesh(f.truth, v + np.array([0.0, 0.0, 0.3]), faces)
    moved = view_bank_bias(root, frames=[f.id])
    assert moved["frames"] == 1 and 0.0 < moved["mean_abs"] <= 0.3 + 1e-3
    with pytest.raises(InputError, match="view bank"):
        view_bank_bias(root, frames=["nope"])
