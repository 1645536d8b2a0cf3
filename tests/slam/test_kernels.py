"""Frontend kernels against closed-form geometry (ray-plane intersections on the real TUM-VI rig)."""

from __future__ import annotations

import jax.numpy as jnp
import jaxlie
import numpy as np
from scipy.ndimage import maximum_filter, minimum_filter

from bamf_jax.sim.rigs import load_rig
from bamf_jax.slam import kernels

NORMAL, OFFSET = np.array([0.1, -0.9, 0.2]) / np.linalg.norm([0.1, -0.9, 0.2]), 2.0  # plane n·X = D (world)


def _plane_inverse_range(rig, T_w_b: jaxlie.SE3) -> np.ndarray:
    """(C, h, w) exact inverse range to the plane of every grid cell's ray (0 where it misses)."""
    out = []
    for c in range(rig.num_cameras):
        cam = rig.camera(c)
        f, ok = cam.unproject(cam.pixel_grid())
        T_w_c = T_w_b @ rig.extrinsic(c).inverse()
        r = np.asarray(f) @ np.asarray(T_w_c.rotation().as_matrix()).T
        o = np.asarray(T_w_c.translation())
        t = (OFFSET - NORMAL @ o) / (r @ NORMAL)
        out.append(np.where(np.asarray(ok) & (t > 0), 1.0 / np.where(t > 0, t, 1.0), 0.0))
    return np.stack(out).astype(np.float32)


def test_warped_depth_matches_the_plane_seen_from_the_new_pose():
    """A keyframe's exact inverse ranges, warped to a pose 0.3 m on and 6° turned, equal the
    destination's own exact inverse ranges (within the half-cell splatting error), in both
    stereo cameras (cross-camera splats included), and cover most of the overlap."""
    rig = load_rig("tumvi").rig.resized(128, 128).feature_grid(8)  # 16×16 grid, 2 cameras
    T_src = jaxlie.SE3.identity()
    # TUM-VI's cameras look along −y of the body: move that way, turn about z.
    T_dst = jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.from_z_radians(np.radians(6.0)), jnp.array([0.05, -0.3, 0.02]))
    src = _plane_inverse_range(rig, T_src)
    want = _plane_inverse_range(rig, T_dst)
    got = np.asarray(kernels.warp_disps(rig, T_src, T_dst, jnp.asarray(src), jnp.asarray(src > 0)))
    assert got.shape == src.shape
    both = (got > 0) & (want > 0)
    assert both.mean() > 0.5
    rel = np.abs(got[both] - want[both]) / want[both]
    assert np.median(rel) < 0.05
    # A splatted point lands within half a cell of its cell centre, so its exact inverse range
    # lies between the extremes of the destination's 3×3 neighbourhood (1%: a maximum of the
    # smooth field can fall between cell centres).
    lo = np.stack([minimum_filter(x, 3) for x in want])
    hi = np.stack([maximum_filter(x, 3) for x in want])
    inner = both & (lo > 0)
    assert inner.mean() > 0.3
    assert np.all((got[inner] >= lo[inner] * 0.99) & (got[inner] <= hi[inner] * 1.01))
    # nothing lands more than a cell away from where the plane is seen
    assert not np.any((got > 0) & (np.stack([maximum_filter(x, 3) for x in want]) == 0))


def test_masked_cells_are_not_warped():
    rig = load_rig("tumvi").rig.resized(128, 128).feature_grid(8)
    T = jaxlie.SE3.identity()
    src = _plane_inverse_range(rig, T)
    got = np.asarray(kernels.warp_disps(rig, T, T, jnp.asarray(src), jnp.zeros(src.shape, bool)))
    assert np.all(got == 0)
    # identity warp of camera 0 alone reproduces camera 0's map where it saw the plane
    mask = np.zeros(src.shape, bool)
    mask[0] = src[0] > 0
    got = np.asarray(kernels.warp_disps(rig, T, T, jnp.asarray(src), jnp.asarray(mask)))
    np.testing.assert_allclose(got[0][mask[0]], src[0][mask[0]], rtol=1e-4)
