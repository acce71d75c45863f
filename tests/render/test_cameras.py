import numpy as np
import pytest

from dhmlite.errors import InputError
from dhmlite.render import (
    FIXED_VIEWS,
    Cameras,
    Framing,
    fixed_directions,
    frame_cameras,
    hand_axes,
    hand_cameras,
    look_at,
    sphere_directions,
)  # fmt: skip


def test_look_at_is_a_rotation_and_looks_at_the_target():
    eyes = np.array([[0, 0, 500.0], [300, 0, 0], [0, -200, 100], [0, 0, -400]])
    R, t = look_at(eyes, np.zeros(3), np.array([0, 0, 1.0]))
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1)
    cam = np.einsum("nij,j->ni", R, np.zeros(3)) + t  # the target in camera coordinates
    assert np.allclose(cam[:, :2], 0, atol=1e-9) and (cam[:, 2] > 0).all()
    assert np.allclose(cam[:, 2], np.linalg.norm(eyes, axis=1))
    # image up (-y) follows world +z where the view allows it
    assert (R[1, 1] @ np.array([0, 0, 1.0])) < -0.99


def test_frame_cameras_fill_the_image_with_every_point(keypoints):
    dirs = sphere_directions(20, seed=3)
    cams = frame_cameras(keypoints, dirs, 96, 128, Framing(distance=400, pad_mm=10, scale=1.2))
    uv, z = cams.project(keypoints)
    assert (z > 0).all()
    assert (uv[..., 0] >= -0.5).all() and (uv[..., 0] <= 127.5).all()
    assert (uv[..., 1] >= -0.5).all() and (uv[..., 1] <= 95.5).all()
    # the box of the grown points spans 1/scale of the image along its tighter axis
    grow = 10 * cams.K[:, 0, 0, None] / z
    span_u = (uv[..., 0] + grow).max(1) - (uv[..., 0] - grow).min(1)
    span_v = (uv[..., 1] + grow).max(1) - (uv[..., 1] - grow).min(1)
    fill = np.maximum(span_u / 128, span_v / 96)
    assert np.allclose(fill, 1 / 1.2, atol=1e-9)
    assert np.allclose(np.linalg.norm(cams.centers - (keypoints.min(0) + keypoints.max(0)) / 2, axis=1), 400)


def test_fixed_views_see_the_hand_from_its_four_sides(keypoints):
    finger, radial, palmar = hand_axes(keypoints)
    assert np.allclose(np.stack([finger, radial, palmar]) @ np.stack([finger, radial, palmar]).T, np.eye(3))
    # a right hand with fingers at +y and the thumb at +x shows its palm to +z
    assert np.allclose(finger, [0, 1, 0], atol=1e-9) and radial[0] > 0.99 and palmar[2] > 0.99
    d = fixed_directions(keypoints)
    assert FIXED_VIEWS == ("top", "bottom", "left", "right")
    assert d[0] @ palmar < -0.99 and d[1] @ palmar > 0.99  # top sees the back, bottom the palm
    assert d[2] @ radial > 0.99 and d[3] @ radial < -0.99  # left: thumb side


def test_hand_cameras_are_seeded_and_put_the_fixed_views_last(keypoints):
    a, fixed = hand_cameras(keypoints, 10, 64, seed=5)
    b, _ = hand_cameras(keypoints, 10, 64, seed=5)
    c, _ = hand_cameras(keypoints, 10, 64, seed=6)
    assert len(a) == 14 and list(fixed) == [10, 11, 12, 13]
    assert np.array_equal(a.R, b.R) and not np.allclose(a.R[:10], c.R[:10])
    assert np.allclose(a.R[10:], c.R[10:])


def test_cameras_index_stack_and_check():
    K = np.tile(np.array([[100.0, 0, 32], [0, 100, 32], [0, 0, 1]]), (3, 1, 1))
    R = np.tile(np.eye(3), (3, 1, 1))
    t = np.array([[0, 0, 100.0], [0, 0, 200], [0, 0, 300]])
    cams = Cameras(K, R, t, 64, 64)
    assert len(cams[1:]) == 2 and np.allclose(cams[[2]].t, t[2])
    assert len(Cameras.stack([cams, cams[0]])) == 4
    uv, z = cams.project(np.zeros((1, 3)))
    assert np.allclose(uv, 32) and np.allclose(z[:, 0], [100, 200, 300])
    with pytest.raises(InputError, match="cameras.R"):
        Cameras(K, R[:2], t, 64, 64)
    with pytest.raises(InputError, match="cameras.t"):
        Cameras(K, R, t * np.nan, 64, 64)
    with pytest.raises(InputError, match="directions"):
        frame_cameras(np.zeros((4, 3)) + [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.zeros((2, 3)), 32)
