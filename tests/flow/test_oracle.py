"""OracleProvider (the oracle inside the jitted SLAM step) against independent exact correspondences.

Reference: our own ray casting of the simulator's box world plus 4x4 pose composition
(``tests/flow/_exact.py``), not the oracle's range-map interpolation nor ``geometry.reproject``.
The provider runs as the step runs it: ``encode`` of each frame's ground truth (``FrameIn``),
the window's ``KeyframeView``, ``correspond`` of an ``EdgeQuery``, jitted."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from bamf_jax.flow._grid import full_to_grid
from bamf_jax.flow.oracle import OracleProvider

from ._exact import exact_targets
from ._graph import frame_in, query, single, stack, window
from .conftest import SIZE, STRIDE

EDGES = [(0, 1, 0, 0), (0, 3, 1, 1), (2, 8, 0, 0), (5, 5, 0, 1), (4, 9, 1, 0)]

_encode = jax.jit(lambda model, frame: model.provider.encode(model, {}, frame))
_correspond = jax.jit(lambda model, win, q: model.provider.correspond(model, {}, win, {}, q))
_mean_flow = jax.jit(lambda model, kf, feats: model.provider.mean_flow(model, {}, kf, feats, None))


def _model(scene, prov, n_frames):
    from bamf_jax.config import SlamConfig
    from bamf_jax.slam.model import build_model

    N = max(n_frames, 3)
    cfg = SlamConfig(image_size=(SIZE, SIZE), window=N - 1, fixed_priors=1, mode="vo", imu_init_keyframes=2)
    return build_model(cfg, scene.rig, 2, (), (), None, prov)


def _window(scene, model, frames, ranges=None, keys=None):
    """The window of ``frames`` (positions in that order) with each frame's ground truth encoded;
    ``ranges(frame)`` overrides the rendered range maps, ``keys`` the keyframe ids (default: the frames)."""
    ranges = ranges or (lambda k: scene.syn.ranges[k])
    ncam = scene.rig.num_cameras
    blank = np.zeros((ncam, SIZE, SIZE), np.uint8)
    feats = [_encode(model, frame_in(blank, gt_T_w_b=scene.gt[k], gt_ranges=ranges(k))) for k in frames]
    return window(frames if keys is None else keys, np.zeros((len(frames), ncam, SIZE, SIZE), np.uint8), stack(feats))


def _oracle(scene, edges, ranges=None, keys=None, frames=None, pad=0, **kw):
    """``OracleProvider(**kw).correspond`` of ``edges`` [(frame i, frame j, ca, cb)] over a window of
    ``frames`` (default: the edges' frames, in order), with ``pad`` invalid rows: numpy
    (target, weight) of the valid rows, and eta."""
    prov = OracleProvider(stride=STRIDE, **kw)
    frames = sorted({e[0] for e in edges} | {e[1] for e in edges}) if frames is None else frames
    pos = {f: k for k, f in enumerate(frames)}
    model = _model(scene, prov, len(frames))
    win = _window(scene, model, frames, ranges, keys)
    n = len(edges)
    h, w = scene.grid.shape[:2]
    q = query([(pos[i], pos[j], a, b) for i, j, a, b in edges], np.zeros((n, h, w, 2)), n + pad)
    target, weight, eta, edges_out = _correspond(model, win, q)
    assert edges_out == {}, "the oracle keeps no per-edge state"
    target, weight = np.asarray(target), np.asarray(weight)
    assert np.all(weight[n:] == 0), "padding rows have no weight"
    return target[:n], weight[:n], eta


def _exact_grid(scene, edges):
    """(E, h, w, 2) exact targets in feature-grid pixels and (E, h, w) validity."""
    out = [exact_targets(scene.syn.world, scene.rig, a, b, scene.gt[i], scene.gt[j], scene.grid) for i, j, a, b in edges]
    return np.stack([full_to_grid(u, STRIDE) for u, _ in out]), np.stack([v for _, v in out])


@pytest.fixture(scope="module")
def exact(flow_scene):
    return _exact_grid(flow_scene, EDGES)


def test_noise_free_targets_are_exact(flow_scene, exact):
    gx, ok = exact
    target, weight, eta = _oracle(flow_scene, EDGES, pad=1)
    assert target.shape == weight.shape == gx.shape and eta is None
    used = weight[..., 0] > 0
    assert np.array_equal(weight[..., 0], weight[..., 1]) and set(np.unique(weight)) <= {0.0, 1.0}
    assert used.sum() > 0.8 * ok.sum(), "most cells in view get weight 1"
    assert not np.any(used & ~ok), "weight only where the exact target is in the target image"
    assert np.isfinite(target).all()
    err = np.linalg.norm(target - gx, axis=-1)[used]
    # Measured: median 2e-5, max 0.011 grid px (bilinear inverse range between pixel centres).
    assert np.median(err) < 1e-3 and err.max() < 0.03


def test_noise_std_matches_noise_px(flow_scene, exact):
    gx, _ = exact
    noise_px = 1.0
    target, weight, _ = _oracle(flow_scene, EDGES, noise_px=noise_px, seed=3)
    used = weight[..., 0] > 0
    d = (target - gx)[used]  # (n, 2)
    assert d.size > 4000
    expect = noise_px / STRIDE  # full-resolution pixels -> grid pixels
    # The sample std of ~5000 normal draws is within ~1% (3 sigma ~3%); the oracle's own
    # interpolation error (< 0.03 grid px) adds < 3% in quadrature. Tolerance: 10%.
    for comp in range(2):
        assert abs(d[:, comp].std() - expect) < 0.1 * expect
    assert abs(d.mean()) < 0.1 * expect


def test_outlier_rate_and_magnitude(flow_scene, exact):
    gx, _ = exact
    rate, outlier_px = 0.2, 16.0
    target, weight, _ = _oracle(flow_scene, EDGES, outlier_rate=rate, outlier_px=outlier_px, seed=5)
    used = weight[..., 0] > 0
    d = np.abs(target - gx)[used]
    is_out = d.max(-1) > 0.05  # inliers are within 0.03 grid px (noise-free test)
    n = is_out.size
    # Uniform jumps in [-2, 2] grid px per component fall under 0.05 in both with probability 6e-4.
    sigma = np.sqrt(rate * (1 - rate) / n)
    assert abs(is_out.mean() - rate) < 4 * sigma + 1e-3, (is_out.mean(), n)
    assert d.max() <= outlier_px / STRIDE + 0.03
    # Weights do not reveal the outliers (the robust kernel has to find them).
    assert np.all(weight[used] == 1.0)


def test_an_edge_keeps_its_noise_while_it_lives(flow_scene):
    """The noise of an edge is a function of the seed and the edge's identity (keyframe ids and
    cameras): the same in every BA round, in any window layout; new for a keyframe that comes back
    (a new id), and for another seed."""
    e = [(0, 3, 0, 0)]
    ta, _, _ = _oracle(flow_scene, e, noise_px=0.5, seed=11)
    np.testing.assert_array_equal(ta, _oracle(flow_scene, e, noise_px=0.5, seed=11)[0])
    # Same edge at other window positions, beside other keyframes and padding.
    # (float32 rounding apart: XLA may vectorise the geometry of a two-edge call differently;
    # on jaxlib 0.12 it differs by 2e-6 px. Another noise draw would differ by ~0.5 px.)
    moved, _, _ = _oracle(flow_scene, e + [(2, 0, 1, 1)], frames=[2, 3, 0], pad=2, noise_px=0.5, seed=11)
    np.testing.assert_allclose(ta, moved[:1], rtol=0, atol=1e-5)
    # Frame 3 back as a new keyframe (id 103): new noise; another seed: new noise.
    assert not np.array_equal(ta, _oracle(flow_scene, e, keys=[0, 103], noise_px=0.5, seed=11)[0])
    assert not np.array_equal(ta, _oracle(flow_scene, e, noise_px=0.5, seed=12)[0])


def test_zero_weight_at_depth_discontinuities_synthetic_step(flow_scene):
    """A range map with a vertical step (1 m | 3 m) at x = 100 px: cells that straddle it get 0."""
    H = W = flow_scene.syn.ranges.shape[-1]
    step = np.full((2, H, W), 3.0, np.float32)
    step[:, :, :100] = 1.0
    # Identity edge: every lens cell maps onto itself.
    target, weight, _ = _oracle(flow_scene, [(0, 0, 0, 0)], ranges=lambda k: step)
    w = weight[0, ..., 0]
    u = flow_scene.grid[..., 0]
    straddle = (np.floor(u) < 100) & (np.floor(u) + 1 >= 100)  # bilinear support crosses the step
    in_lens = w.sum() > 0
    assert in_lens and straddle.any()
    assert np.all(w[straddle] == 0)
    far = np.abs(u - 99.5) > 2
    d_ok = flow_scene.ranges_at_grid(0, 0) > 0
    assert np.mean(w[far & d_ok] == 1) > 0.95
    # Identity edge: exact targets are the grid itself.
    np.testing.assert_allclose(target[0][w > 0], full_to_grid(flow_scene.grid, STRIDE)[w > 0], atol=2e-3)


def test_zero_weight_at_rendered_depth_discontinuities(flow_scene):
    """On the rendered room: where our own ray casting finds neighbouring pixels (the bilinear
    support of a grid centre) at ranges differing by > 25%, the oracle must give weight 0."""
    from ._exact import exact_ranges

    scene = flow_scene
    i, a = 4, 0
    lo = np.floor(scene.grid)
    r = np.stack([exact_ranges(scene.syn.world, scene.rig, a, scene.gt[i], lo + np.array(o, float))[0]
                  for o in ((0, 0), (1, 0), (0, 1), (1, 1))], -1)
    finite = np.all(np.isfinite(r), -1)
    jump = finite & (r.max(-1) > 1.25 * r.min(-1))
    assert jump.sum() >= 3, "the scene has occlusion boundaries in view"
    _, weight, _ = _oracle(scene, [(i, i, a, a)])
    assert np.all(weight[0][jump] == 0)


def test_mean_flow_is_the_exact_mean_flow(flow_scene):
    scene = flow_scene
    model = _model(scene, OracleProvider(stride=STRIDE), 2)
    win = _window(scene, model, [0, 6])
    gx, ok = _exact_grid(scene, [(0, 6, 0, 0)])
    ref = np.linalg.norm(gx[0] - full_to_grid(scene.grid, STRIDE), axis=-1)[ok[0]].mean()
    mf = _mean_flow(model, single(win, 0), single(win, 1).feats)
    assert float(mf) == pytest.approx(ref, rel=0.03)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(noise_px=-0.1), r"noise_px=-0.1"),
        (dict(outlier_rate=1.5), r"outlier_rate=1.5"),
        (dict(outlier_rate=-0.01), r"outlier_rate=-0.01"),
    ],
)
def test_bad_arguments_raise(kw, match):
    with pytest.raises(ValueError, match=match):
        OracleProvider(stride=STRIDE, **kw)


def test_encode_needs_ground_truth(flow_scene):
    model = _model(flow_scene, OracleProvider(stride=STRIDE), 2)
    with pytest.raises(ValueError, match="no ground truth"):
        model.provider.encode(model, {}, frame_in(np.zeros((2, SIZE, SIZE), np.uint8)))


def test_key_is_the_keyframe_id_not_the_frame(flow_scene):
    """The noise is keyed by keyframe id, the ground truth by the frame (its encoded data)."""
    e = [(0, 3, 0, 0)]
    ref, _, _ = _oracle(flow_scene, e)
    np.testing.assert_array_equal(_oracle(flow_scene, e, keys=[100, 101])[0], ref)
    noisy = _oracle(flow_scene, e, keys=[100, 101], noise_px=0.5, seed=11)[0]
    np.testing.assert_array_equal(noisy, _oracle(flow_scene, e, keys=[100, 101], noise_px=0.5, seed=11)[0])
    assert not np.array_equal(noisy, _oracle(flow_scene, e, noise_px=0.5, seed=11)[0])


def test_points_hidden_behind_a_nearer_surface_get_zero_weight(flow_scene):
    """Camera 0 sees a 5 m sphere around itself; camera 1's range map shows the same sphere on
    its right half and a 1 m surface on its left half. Cross-camera targets that land on the
    left half are hidden (no true correspondence): weight 0; on the right half: weight 1."""
    H = W = flow_scene.syn.ranges.shape[-1]
    maps = np.full((2, H, W), 5.0, np.float32)
    maps[1, :, : W // 2] = 1.0
    target, weight, _ = _oracle(flow_scene, [(0, 0, 0, 1)], ranges=lambda k: maps)
    w = weight[0, ..., 0]
    u, v = np.moveaxis((target[0] + 0.5) * STRIDE - 0.5, -1, 0)  # target pixel, native resolution
    projected = np.any(target[0] != 0, -1)  # the provider writes 0 where the projection is not finite
    inside = projected & (u >= 1) & (u <= W - 2) & (v >= 1) & (v <= H - 2)
    left, right = inside & (u < W // 2 - 2), inside & (u > W // 2 + 2)
    assert left.sum() > 10 and right.sum() > 10
    assert np.all(w[left] == 0)
    assert np.mean(w[right] == 1) > 0.95
