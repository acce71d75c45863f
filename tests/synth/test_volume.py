import numpy as np
from scipy import ndimage

from dhmlite.synth import sdf
from dhmlite.synth.volume import grid_points, marching_cubes, sample_narrow_band, upsample_linear


def test_upsample_matches_scipy_map_coordinates():
    c = np.random.default_rng(0).normal(size=(7, 9, 5)).astype(np.float32)
    for k, shape in ((3, (19, 25, 13)), (4, (25, 30, 17)), (2, (13, 17, 9))):
        m = np.meshgrid(*[np.arange(n) / k for n in shape], indexing="ij")
        ref = ndimage.map_coordinates(c, m, order=1)
        assert np.abs(upsample_linear(c, k, shape) - ref).max() < 1e-5


def capsule(p):
    return sdf.round_cone(p, (0.0, 0, 0), (30.0, 5, 0), 9.0, 6.0)


def test_narrow_band_equals_dense_sampling_near_the_surface():
    lo, hi = np.array([-12.0, -12, -12]), np.array([42.0, 20, 12])
    vol = sample_narrow_band(capsule, lo, hi, 1.0, coarse_factor=3)
    dense = capsule(grid_points(lo, vol.values.shape, 1.0)).reshape(vol.values.shape)
    near = np.abs(dense) < 1.8  # every sample marching cubes reads
    assert vol.band[near].all()
    assert np.abs(vol.values - dense)[near].max() < 1e-5
    assert (np.sign(vol.values) == np.sign(dense))[np.abs(dense) > 0.5].all()


def test_marching_cubes_of_a_sphere():
    def sphere(p):
        return np.linalg.norm(p, axis=1) - 10.0

    vol = sample_narrow_band(sphere, (-13, -13, -13), (13, 13, 13), 0.75)
    v, f = marching_cubes(vol)
    import trimesh

    m = trimesh.Trimesh(v, f, process=False)
    assert m.is_watertight and m.volume > 0  # outward faces
    assert abs(m.volume - 4 / 3 * np.pi * 1000) / (4 / 3 * np.pi * 1000) < 0.01
    assert np.abs(np.linalg.norm(v, axis=1) - 10).max() < 0.05


def test_round_cone_and_capped_cone_against_dense_point_clouds():
    """Exact SDFs: |d| equals the distance to a dense sample of the surface (outside)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    p = rng.uniform(-25, 45, size=(400, 3))
    # the surface, sampled as the zero set of a fine grid evaluated by the function itself
    # would be circular; instead sample the solids analytically: union of spheres along the axis
    t = np.linspace(0, 1, 600)
    a, b, r1, r2 = np.zeros(3), np.array([30.0, 5, 0]), 9.0, 6.0
    centres = a + t[:, None] * (b - a)
    radii = r1 + t * (r2 - r1)
    d_union = (np.linalg.norm(p[:, None] - centres[None], axis=-1) - radii[None]).min(1)
    d = sdf.round_cone(p, a, b, r1, r2)
    out = d > 0.5
    assert np.allclose(d[out], d_union[out], atol=0.05)  # hull of spheres = round cone (outside)
    # capped cone: dense surface samples (discs + lateral surface)
    u, ang = np.meshgrid(np.linspace(0, 1, 200), np.linspace(0, 2 * np.pi, 200))
    rad = 9.0 + u * (6.0 - 9.0)
    side = np.stack([u * 30.0, rad * np.cos(ang), rad * np.sin(ang)], -1).reshape(-1, 3)
    rr, ang2 = np.meshgrid(np.linspace(0, 1, 80), np.linspace(0, 2 * np.pi, 200))
    cap0 = np.stack([0 * rr, 9.0 * rr * np.cos(ang2), 9.0 * rr * np.sin(ang2)], -1).reshape(-1, 3)
    cap1 = np.stack([30.0 + 0 * rr, 6.0 * rr * np.cos(ang2), 6.0 * rr * np.sin(ang2)], -1).reshape(-1, 3)
    ref = cKDTree(np.concatenate([side, cap0, cap1])).query(p)[0]
    got = sdf.capped_cone(p, (0.0, 0, 0), (30.0, 0, 0), 9.0, 6.0)
    assert np.allclose(np.abs(got), ref, atol=0.3)


def test_fast_parity_distance_agrees_with_the_winding_number_version(template):
    """The scans' signed distance (Open3D parity sign) against the robust reference
    (libigl fast winding number sign) near the template's surface."""
    from dhmlite.synth.scans import mesh_distance

    rng = np.random.default_rng(2)
    v = template.verts
    p = v[rng.integers(0, len(v), 20000)] + rng.normal(0, 2.0, (20000, 3))
    fast = mesh_distance(v, template.faces)(p)
    ref = mesh_distance(v, template.faces, sign="winding")(p)
    assert np.abs(fast - ref).max() < 1e-4


def test_decimate_reaches_the_target(template):
    from dhmlite.synth.scans import decimate

    v, f = decimate(template.verts, template.faces, 6000)
    assert abs(len(f) - 6000) <= 60
    from dhmlite.synth.scans import mesh_distance

    assert np.abs(mesh_distance(template.verts, template.faces)(v)).max() < 1.0  # stays on the surface
