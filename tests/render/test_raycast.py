import numpy as np
import pytest

from dhmlite.errors import InputError
from dhmlite.render import camera_rays, frame_cameras, raycast_depth, sphere_directions
from tests.render.reference import numpy_raycast


def test_raycast_depth_matches_a_numpy_intersector(blob_mesh):
    verts, faces = blob_mesh
    cams = frame_cameras(verts, sphere_directions(3, seed=1), 40, 48, up=np.array([0, 1.0, 0]))
    depth, face = raycast_depth(verts, faces, cams, return_faces=True)
    ref, ref_face = numpy_raycast(verts, faces, cams)
    assert depth.dtype == np.float32 and depth.shape == (3, 40, 48)
    both = (depth > 0) & (ref > 0)
    assert both.sum() > 800
    assert np.abs(depth - ref)[both].max() < 1e-3  # mm, float32 Embree vs float64
    # silhouettes: the same pixels hit, but for rays that graze an edge within float32
    assert ((depth > 0) != (ref > 0)).sum() <= 2
    assert (face[both] == ref_face[both]).mean() > 0.995


def test_depth_is_camera_z_of_the_hit_point(blob_mesh):
    verts, faces = blob_mesh
    cams = frame_cameras(verts, sphere_directions(2, seed=4), 32, 32, up=np.array([0, 1.0, 0]))
    depth = raycast_depth(verts, faces, cams)
    rays = camera_rays(cams).astype(np.float64)
    hit = rays[..., :3] + depth[..., None] * rays[..., 3:]  # world points
    cam = np.einsum("nij,nhwj->nhwi", cams.R, hit) + cams.t[:, None, None]
    m = depth > 0
    assert np.allclose(cam[..., 2][m], depth[m], rtol=1e-6)
    # and the hit point projects back onto its own pixel centre
    img = np.einsum("nij,nhwj->nhwi", cams.K, cam)
    v, u = np.mgrid[0:32, 0:32]
    assert np.allclose((img[..., 0] / img[..., 2])[m], np.broadcast_to(u, m.shape)[m], atol=1e-3)
    assert np.allclose((img[..., 1] / img[..., 2])[m], np.broadcast_to(v, m.shape)[m], atol=1e-3)


def test_raycast_rejects_bad_meshes(blob_mesh):
    verts, faces = blob_mesh
    cams = frame_cameras(verts, sphere_directions(1), 16)
    with pytest.raises(InputError, match="faces"):
        raycast_depth(verts, faces + len(verts), cams)
    with pytest.raises(InputError, match="verts"):
        raycast_depth(verts[:, :2], faces, cams)
