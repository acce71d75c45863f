import numpy as np
import pytest
import trimesh

from dhmlite.rig.hand import KEYPOINT_NAMES


def ellipsoid(radii, centre, subdivisions=3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(m.vertices) * np.asarray(radii) + np.asarray(centre), np.asarray(m.faces)


def blobs(subdivisions=3):
    """A hand-scale scene of two ellipsoids (a 'palm' and a 'finger' in front of it), so
    that some views see one occlude the other. Counter-clockwise outside."""
    v1, f1 = ellipsoid([45.0, 60.0, 15.0], [0.0, 0.0, 0.0], subdivisions)
    v2, f2 = ellipsoid([9.0, 40.0, 9.0], [20.0, 20.0, 35.0], subdivisions - 1)
    return np.concatenate([v1, v2]), np.concatenate([f1, f2 + len(v1)])


@pytest.fixture
def blob_mesh():
    return blobs()


@pytest.fixture
def keypoints():
    """21 keypoints of a flat right hand (mm) in z = 0: fingers +y, thumb +x, so the palm faces +z."""
    kp = np.zeros((21, 3))
    idx = {n: i for i, n in enumerate(KEYPOINT_NAMES)}
    kp[idx["b_r_wrist"]] = [10, -70, 0]
    for k, (finger, x) in enumerate([("index", 30), ("middle", 10), ("ring", -10), ("pinky", -28)]):
        for j, y in enumerate([0, 40, 65, 85]):
            name = f"b_r_{finger}{j + 1}" if j < 3 else f"b_r_{finger}_null"
            kp[idx[name]] = [x, y - 5 * k * (j > 0), 0]
    for j, (x, y) in enumerate([(35, -40), (55, -15), (70, 5), (82, 22)]):
        name = f"b_r_thumb{j + 1}" if j < 3 else "b_r_thumb_null"
        kp[idx[name]] = [x, y, 0]
    return kp
