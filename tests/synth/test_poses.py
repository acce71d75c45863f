import numpy as np
import torch

from dhmlite.rig.hand import DIGITS
from dhmlite.synth import poses as P
from dhmlite.synth.skeleton import template_bind
from dhmlite.synth.template import FINGER_RADII, THUMB_RADII


def rotation_axis_angle(R):
    w, V = np.linalg.eig(R)
    axis = np.real(V[:, np.argmin(np.abs(w - 1))])
    return axis, np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))


def test_swing_is_twist_free_and_hits_its_direction():
    rng = np.random.default_rng(0)
    f, a = rng.uniform(-20, 90, 50), rng.uniform(-25, 25, 50)
    R = P.swing(torch.as_tensor(f), torch.as_tensor(a)).numpy()
    for k in range(50):
        fr, ar = np.deg2rad(f[k]), np.deg2rad(a[k])
        Ry = np.array([[np.cos(ar), 0, np.sin(ar)], [0, 1, 0], [-np.sin(ar), 0, np.cos(ar)]])
        Rz = np.array([[np.cos(-fr), -np.sin(-fr), 0], [np.sin(-fr), np.cos(-fr), 0], [0, 0, 1]])
        want = Ry @ Rz @ np.array([-1.0, 0, 0])
        assert np.allclose(R[k] @ [-1.0, 0, 0], want, atol=1e-12)
        axis, ang = rotation_axis_angle(R[k])
        if ang > 1e-6:
            assert abs(axis[0]) < 1e-9  # the axis is perpendicular to the bone: no twist


def test_interphalangeal_joints_flex_about_z_only():
    a, _, _ = P.sample_grasps(np.random.default_rng(1), 200)
    R = P.angles_to_rotations(a).numpy()
    for f in P.FINGERS:
        for j in DIGITS[f][1:3]:
            assert np.allclose(R[:, j, 2], [0, 0, 1], atol=1e-12)  # z stays z
    assert np.allclose(R[:, DIGITS["thumb"][3], 2], [0, 0, 1], atol=1e-12)
    assert np.allclose(R[:, DIGITS["thumb"][0]], np.eye(3))


def test_flexion_angles_read_back():
    a = np.zeros((1, 21))
    a[0, P._A["index_pip"]] = 37.0
    a[0, P._A["ring_mcp_flex"]] = 64.0
    fl = P.flexion_angles(P.angles_to_rotations(a))[0].numpy()
    assert np.isclose(fl[DIGITS["index"][1]], 37.0) and np.isclose(fl[DIGITS["ring"][0]], 64.0)


def test_library_size_limits_and_variety():
    a, g, names = P.sample_grasps(np.random.default_rng(2), 1070)
    assert a.shape == (1070, 21)
    assert (a >= P.LIMITS[:, 0]).all() and (a <= P.LIMITS[:, 1]).all()
    assert len(names) >= 15 and np.bincount(g).min() >= 1070 // len(names)
    for must in ("power", "precision", "lateral", "hook", "tripod", "spherical", "fist", "flat",
                 "point", "pinch", "spread", "ok"):
        assert must in names


def test_segment_distance_against_dense_sampling():
    rng = np.random.default_rng(3)
    p1, q1, p2, q2 = (torch.as_tensor(rng.normal(0, 10, (40, 3))) for _ in range(4))
    d = P.segment_distance(p1, q1, p2, q2).numpy()
    t = np.linspace(0, 1, 401)
    for k in range(40):  # slow obvious reference
        s1 = p1[k].numpy() + t[:, None] * (q1[k] - p1[k]).numpy()
        s2 = p2[k].numpy() + t[:, None] * (q2[k] - p2[k]).numpy()
        ref = np.linalg.norm(s1[:, None] - s2[None], axis=-1).min()
        assert ref - 0.1 <= d[k] <= ref + 1e-9


def test_penetration_flags_crossed_fingers():
    bind = template_bind()
    caps = P.hand_capsules(bind[:, :3, 3], FINGER_RADII, THUMB_RADII)
    a = np.zeros((3, 21))
    a[1, P._A["index_mcp_abd"]], a[1, P._A["middle_mcp_abd"]] = 25.0, -25.0  # crossed
    a[2] = P.GRASPS["fist"][0]
    depth = P.penetration_depth(P.angles_to_rotations(a), bind, caps).numpy()
    assert depth[0] < 0.5  # flat: fingers side by side
    assert depth[1] > 5.0


def test_random_rotations_are_rotations_within_the_angle():
    R = P.random_rotations(np.random.default_rng(4), 100, 35.0)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    ang = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert ang.max() <= 35.0 + 1e-9 and ang.max() > 25


def test_resolve_penetration_backs_out_and_keeps_free_poses():
    bind = template_bind()
    caps = P.hand_capsules(bind[:, :3, 3], FINGER_RADII, THUMB_RADII)
    a = np.zeros((2, 21))
    a[1, P._A["index_mcp_abd"]], a[1, P._A["middle_mcp_abd"]] = 25.0, -25.0  # crossed
    b = P.resolve_penetration(a, bind, caps, tol=1.5)
    assert np.array_equal(b[0], a[0])
    depth = P.penetration_depth(P.angles_to_rotations(b), bind, caps).numpy()
    assert depth[1] <= 1.5 + 0.3
    assert (b >= P.LIMITS[:, 0]).all() and (b <= P.LIMITS[:, 1]).all()


def test_close_contacts_brings_thumb_to_the_index_tip():
    from dhmlite.rig.hand import PARENTS
    from dhmlite.rig.kinematics import forward_kinematics

    bind = template_bind()
    a, g, names = P.sample_grasps(np.random.default_rng(5), 6, ["pinch", "ok", "flat"])
    b = P.close_contacts(a, [names[k] for k in g], bind, gap_mm=13.0)
    p = forward_kinematics(P.angles_to_rotations(b), torch.as_tensor(bind), PARENTS)[:, :, :3, 3].numpy()
    d = np.linalg.norm(p[:, DIGITS["thumb"][-1]] - p[:, DIGITS["index"][-1]], axis=1)
    contact = np.array([names[k] != "flat" for k in g])
    assert np.median(np.abs(d[contact] - 13.0)) < 0.5 and np.all(np.abs(d[contact] - 13.0) < 3.0)  # limits may stop it
    assert np.array_equal(b[~contact], a[~contact])
