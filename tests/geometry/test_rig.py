"""``Rig.lens_masks`` / ``Rig.pixel_bearings``: the pixels inside each lens, against a roundtrip
truth (float64) and against the per-camera eager unprojection they replace."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

from bamf_jax.geometry import KannalaBrandt, Pinhole, Rig, transforms
from bamf_jax.geometry import rig as rig_module
from tests.geometry.calib import tumvi_cameras


def _clipped_rig() -> Rig:
    """Two 128×128 fisheyes whose model ends inside the image: θ_d = θ (1 - 0.1 θ²) stops
    increasing at θ_max = 104.6°, a disc of radius 73 px, short of the corners (90 px)."""
    cam = KannalaBrandt(60.0, 60.0, 63.5, 63.5, -0.1, 0.0, 0.0, 0.0, width=128, height=128)
    return Rig.create([cam, cam.replace(cx=50.0, fy=55.0)], [jaxlie.SE3.identity()] * 2)


@pytest.fixture(scope="module")
def tumvi_rig():
    pairs = tumvi_cameras()
    return Rig.create([c for c, _ in pairs], [transforms.se3_from_matrix(T) for _, T in pairs])


def _eager_unprojection(rig: Rig):
    """What the drivers and ``RigTables.of`` computed before: each camera's eager unprojection."""
    out = [rig.camera(k).unproject(rig.camera(k).pixel_grid()) for k in range(rig.num_cameras)]
    return np.stack([np.asarray(f) for f, _ in out]), np.stack([np.asarray(v) for _, v in out])


@jax.jit
def _roundtrip_px(cam, uv):
    f, _ = cam.unproject(uv)
    uv2, ok = cam.project(f)
    return jnp.linalg.norm(uv2 - uv, axis=-1), ok


def test_lens_masks_are_the_pixels_that_round_trip():
    """A pixel is inside the lens iff unprojecting and projecting it again returns it (float64
    truth: outside, the unprojection clamps θ to θ_max and lands elsewhere, ≥ 0.01 px away)."""
    rig = _clipped_rig()
    masks = rig.lens_masks()
    assert masks.shape == (2, 128, 128) and masks.dtype == bool
    assert np.all((0.8 < masks.mean((1, 2))) & (masks.mean((1, 2)) < 0.95))  # clipped, not empty
    with jax.enable_x64(True):
        for k in range(rig.num_cameras):
            cam = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), rig.camera(k))
            err, ok = jax.device_get(_roundtrip_px(cam, cam.pixel_grid(dtype=jnp.float64)))
            np.testing.assert_array_equal(masks[k], (err < 1e-6) & ok, err_msg=f"camera {k}")


def test_lens_masks_equal_the_eager_unprojection(tumvi_rig):
    """The full-resolution TUM-VI rig (its model covers the whole 512×512 image) and the clipped
    rig: the same masks as the per-camera eager unprojection, the bearings to float32 rounding."""
    for rig in (tumvi_rig, _clipped_rig()):
        bearings, valid = rig.pixel_bearings()
        ref_bearings, ref_valid = _eager_unprojection(rig)
        np.testing.assert_array_equal(rig.lens_masks(), ref_valid)
        np.testing.assert_array_equal(valid, ref_valid)
        # float32 rounding of the iterative unprojection, jitted against eager: within 1e-6 (the
        # earlier bound) on jaxlib 0.10.2, 3.8e-6 (22 of 98304 components, near the lens edge) on 0.12.1
        np.testing.assert_allclose(bearings, ref_bearings, rtol=0, atol=1e-5)
    assert tumvi_rig.lens_masks().all()


def test_pinhole_lens_is_the_whole_image():
    cam = Pinhole(50.0, 50.0, 31.5, 23.5, width=64, height=48)
    masks = Rig.create([cam], [jaxlie.SE3.identity()]).lens_masks()
    assert masks.shape == (1, 48, 64) and masks.all()


def test_lens_masks_compile_once_per_model_and_size(tumvi_rig):
    """New intrinsics of the same model and size reuse the program (no fresh closure per call)."""
    small = tumvi_rig.resized(64, 64)
    small.lens_masks()
    n = rig_module._pixel_bearings._cache_size()
    other = small.replace(cameras=small.cameras.replace(fx=small.cameras.fx * 1.1, k1=small.cameras.k1 * 0.9))
    other.lens_masks()
    small.lens_masks()
    assert rig_module._pixel_bearings._cache_size() == n
    tumvi_rig.resized(32, 32).lens_masks()
    assert rig_module._pixel_bearings._cache_size() == n + 1
