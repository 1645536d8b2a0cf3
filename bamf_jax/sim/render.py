"""Vectorized per-pixel ray casting of a :class:`~bamf_jax.sim.world.World` through a camera rig.

Each pixel's ray is the unit bearing ``cam.unproject(uv)`` (any angle, also beyond 90° for the
~190° TUM-VI lens), rotated into the world. Boxes are intersected with the slab test (Kay &
Kajiya 1986), unrolled over the static number of boxes so that XLA fuses the whole frame into a
single loop over pixels; textures are evaluated at the hit point. The returned range is the
exact distance along the unit ray (= ``|p_c|``, metres, i.e. ``1 / disp``).

Pixels outside the lens's valid area are black with range 0. With ``supersample = s > 1`` the
intensity is the mean of ``s x s`` sub-pixel rays and the range is that of the pixel centre ray.

Static (recompiles): number of cameras, image size, supersampling, number of boxes.
Traced: poses, box coordinates and texture parameters, bearings, gains.
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from bamf_jax.sim.world import World, texture, wrap

_EPS_T = 1e-4  # metres; hits closer than this are ignored (no self-hits, no hits behind)
_FAR = 1e4


@flax.struct.dataclass
class RigRays:
    """Per-camera unit bearings in the camera frame and the camera-from-body extrinsics.

    ``bearings`` (N, H*s, W*s, 3) float32 (sub-pixel rays when ``supersample`` s > 1, ordered so
    that reshaping to (N, H, s, W, s, 3) groups a pixel's sub-rays); ``valid`` (N, H*s, W*s);
    ``centre_bearings`` (N, H, W, 3) and ``centre_valid`` (N, H, W) at pixel centres;
    ``R_b_c`` (N,3,3), ``t_b_c`` (N,3) float64 host arrays (camera pose in the body frame).
    """

    bearings: jnp.ndarray
    valid: jnp.ndarray
    centre_bearings: jnp.ndarray
    centre_valid: jnp.ndarray
    R_b_c: np.ndarray = flax.struct.field(pytree_node=False)
    t_b_c: np.ndarray = flax.struct.field(pytree_node=False)
    supersample: int = flax.struct.field(pytree_node=False, default=1)

    @property
    def num_cameras(self) -> int:
        return int(self.centre_bearings.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height)."""
        return int(self.centre_bearings.shape[2]), int(self.centre_bearings.shape[1])


@jax.jit
def _unproject(cam, uv):
    return cam.unproject(uv)


def rig_rays(rig, supersample: int = 1) -> RigRays:
    """Bearings of every pixel of every camera of ``rig`` (a :class:`bamf_jax.geometry.Rig`)."""
    if int(supersample) < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    s = int(supersample)
    bear, val, cb, cv = [], [], [], []
    for k in range(rig.num_cameras):
        cam = rig.camera(k)
        uv = jnp.asarray(cam.pixel_grid(), jnp.float32)  # (H, W, 2)
        b, v = _unproject(cam, uv)
        cb.append(b)
        cv.append(v)
        if s == 1:
            bear.append(b)
            val.append(v)
            continue
        off = (jnp.arange(s, dtype=jnp.float32) + 0.5) / s - 0.5
        H, W = uv.shape[0], uv.shape[1]
        # (H, s, W, s, 2) sub-pixel positions, row-major within each pixel
        u_sub = uv[:, None, :, None, 0] + off[None, None, None, :]
        v_sub = uv[:, None, :, None, 1] + off[None, :, None, None]
        uv_sub = jnp.stack(jnp.broadcast_arrays(u_sub, v_sub), axis=-1).reshape(H * s, W * s, 2)
        b2, v2 = _unproject(cam, uv_sub)
        bear.append(b2)
        val.append(v2)
    # T_b_c on the host in float64 (from the rig's exact float32 T_c_b values)
    v = np.asarray(rig.T_c_b.wxyz_xyz, np.float64)
    R_c_b = Rotation.from_quat(v[:, :4], scalar_first=True).as_matrix()
    R_b_c = np.transpose(R_c_b, (0, 2, 1))
    t_b_c = -np.einsum("nij,nj->ni", R_b_c, v[:, 4:])
    return RigRays(
        bearings=jnp.stack(bear).astype(jnp.float32), valid=jnp.stack(val),
        centre_bearings=jnp.stack(cb).astype(jnp.float32), centre_valid=jnp.stack(cv),
        R_b_c=R_b_c, t_b_c=t_b_c, supersample=s,
    )


def _world_rays(o_w, R_w_c, bear):
    """World-frame ray directions (3 arrays (N,H,W)) and origins (3 arrays (N,1,1))."""
    R = R_w_c[:, :, :, None, None]  # (N,3,3,1,1)
    bx, by, bz = bear[..., 0], bear[..., 1], bear[..., 2]
    d = [R[:, i, 0] * bx + R[:, i, 1] * by + R[:, i, 2] * bz for i in range(3)]
    o = [o_w[:, i, None, None] for i in range(3)]
    return d, o


@jax.jit
def _hit(world: World, o_w: jnp.ndarray, R_w_c: jnp.ndarray, bear: jnp.ndarray, valid: jnp.ndarray):
    """Nearest hit of rays (N,H,W) of N cameras at ``o_w`` (N,3), rotation ``R_w_c`` (N,3,3):
    range (N,H,W) (0 where invalid or no hit) and the index of the box hit (N,H,W) int32."""
    d, o = _world_rays(o_w, R_w_c, bear)
    inv = [1.0 / jnp.where(jnp.abs(di) < 1e-12, 1e-12, di) for di in d]
    t_best = jnp.full(bear.shape[:-1], _FAR, jnp.float32)
    i_best = jnp.zeros(bear.shape[:-1], jnp.int32)
    lo, hi = world.lo, world.hi
    for b in range(world.num_boxes):
        t0 = [(lo[b, i] - o[i]) * inv[i] for i in range(3)]
        t1 = [(hi[b, i] - o[i]) * inv[i] for i in range(3)]
        tn = jnp.maximum(jnp.maximum(jnp.minimum(t0[0], t1[0]), jnp.minimum(t0[1], t1[1])),
                         jnp.minimum(t0[2], t1[2]))
        tf = jnp.minimum(jnp.minimum(jnp.maximum(t0[0], t1[0]), jnp.maximum(t0[1], t1[1])),
                         jnp.maximum(t0[2], t1[2]))
        t = jnp.where(tn > _EPS_T, tn, tf) if world.shell[b] else tn  # a shell seen from inside: exit
        hit = (tn <= tf) & (t > _EPS_T) & (t < t_best)
        t_best = jnp.where(hit, t, t_best)
        i_best = jnp.where(hit, b, i_best)
    ok = valid & (t_best < _FAR)
    # One fusion for both outputs (without the barrier XLA computes the box loop twice).
    return jax.lax.optimization_barrier((jnp.where(ok, t_best, 0.0), i_best))


def _shade(world: World, o_w, R_w_c, bear, rng, i_best) -> jnp.ndarray:
    """Texture intensity in [0,1] at the hits (0 where ``rng == 0``).

    A separate jit from :func:`_hit`: a gather whose indices come out of the box loop in the same
    XLA computation re-runs the loop per gather (measured 6x slower on CPU)."""
    d, o = _world_rays(o_w, R_w_c, bear)
    p = [o[i] + rng * d[i] for i in range(3)]
    # The hit face: the winning box's face plane closest to the hit point.
    blo = [jnp.take(world.lo[:, i], i_best) for i in range(3)]
    bhi = [jnp.take(world.hi[:, i], i_best) for i in range(3)]
    dist = [jnp.minimum(jnp.abs(p[i] - blo[i]), jnp.abs(p[i] - bhi[i])) for i in range(3)]
    side = [(jnp.abs(p[i] - bhi[i]) < jnp.abs(p[i] - blo[i])).astype(jnp.int32) for i in range(3)]
    ax0 = (dist[0] <= dist[1]) & (dist[0] <= dist[2])
    ax1 = ~ax0 & (dist[1] <= dist[2])
    axis = jnp.where(ax0, 0, jnp.where(ax1, 1, 2))
    face = 2 * axis + jnp.where(ax0, side[0], jnp.where(ax1, side[1], side[2]))
    if world.tex_period is not None:  # translated copies of boxes share their texture
        p = [wrap(p[i], jnp.take(world.tex_period[:, i], i_best)) for i in range(3)]
    u = jnp.where(ax0, p[1], p[0])
    v = jnp.where(axis == 2, p[1], p[2])
    idx = i_best * 6 + face
    tab = lambda a: jnp.take(a.reshape(-1), idx)  # noqa: E731
    val = texture(u, v, tab(world.seed), tab(world.base), tab(world.contrast), tab(world.freq),
                  tab(world.checker))
    return jnp.where(rng > 0, val, 0.0)


@functools.partial(jax.jit, static_argnames=("supersample",))
def _shade_image(world: World, o_w, R_w_c, bear, rng, i_best, centre_rng, gain, supersample: int):
    N, H, W = centre_rng.shape
    s = supersample
    val = _shade(world, o_w, R_w_c, bear, rng, i_best)
    if s > 1:
        val = val.reshape(N, H, s, W, s).mean(axis=(2, 4))
    img = jnp.clip(val * gain[:, None, None], 0.0, 1.0) * 255.0
    return jnp.where(centre_rng > 0, jnp.round(img), 0.0).astype(jnp.uint8)


def camera_poses(rays: RigRays, R_w_b: np.ndarray, p_w_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Host float64 composition ``T_w_c = T_w_b @ T_b_c`` for every camera: (N,3,3), (N,3)."""
    R_w_b = np.asarray(R_w_b, np.float64)
    p_w_b = np.asarray(p_w_b, np.float64)
    R_w_c = np.einsum("ij,njk->nik", R_w_b, rays.R_b_c)
    o_w = p_w_b[None, :] + np.einsum("ij,nj->ni", R_w_b, rays.t_b_c)
    return R_w_c, o_w


def render_frame(world: World, rays: RigRays, R_w_b: np.ndarray, p_w_b: np.ndarray,
                 gain: np.ndarray | float = 1.0) -> tuple[jax.Array, jax.Array]:
    """Render every camera of the rig at body pose ``(R_w_b (3,3), p_w_b (3,))``.

    Returns device arrays ``images`` (N,H,W) uint8 and ``ranges`` (N,H,W) float32 metres (0 where
    invalid). ``gain`` (N,) or scalar multiplies the intensity (exposure/gain changes). The call
    is asynchronous; ``np.asarray`` on the results waits for it.
    """
    R_w_c, o_w = camera_poses(rays, R_w_b, p_w_b)
    g = jnp.asarray(np.broadcast_to(np.asarray(gain, np.float32), (rays.num_cameras,)))
    o_w = jnp.asarray(o_w, jnp.float32)
    R_w_c = jnp.asarray(R_w_c, jnp.float32)
    rng, i_best = _hit(world, o_w, R_w_c, rays.bearings, rays.valid)
    centre_rng = rng
    if rays.supersample > 1:
        centre_rng, _ = _hit(world, o_w, R_w_c, rays.centre_bearings, rays.centre_valid)
    img = _shade_image(world, o_w, R_w_c, rays.bearings, rng, i_best, centre_rng, g,
                       supersample=rays.supersample)
    return img, centre_rng


@functools.partial(jax.jit, static_argnames=("supersample",))
def _shade_radiance(world: World, o_w, R_w_c, bear, rng, i_best, centre_rng, supersample: int):
    N, H, W = centre_rng.shape
    s = supersample
    val = _shade(world, o_w, R_w_c, bear, rng, i_best)
    if s > 1:
        val = val.reshape(N, H, s, W, s).mean(axis=(2, 4))
    return jnp.where(centre_rng > 0, val, 0.0)


def render_radiance(world: World, rays: RigRays, R_w_c: np.ndarray, o_w: np.ndarray
                    ) -> tuple[jax.Array, jax.Array]:
    """Scene radiance of every camera at its own pose ``(R_w_c (N,3,3), o_w (N,3))`` (host
    float64, e.g. from :func:`camera_poses`; each camera may be at a different time, as in
    the sub-frames of a motion-blurred exposure).

    Returns device arrays ``radiance`` (N,H,W) float32 in [0, 1] (the texture value, before
    any gain, vignetting or quantisation; 0 where invalid) and ``ranges`` (N,H,W) float32 of
    the pixel centre rays. :mod:`bamf_jax.sim.photometric` turns radiance into sensor values."""
    o = jnp.asarray(np.asarray(o_w, np.float64), jnp.float32)
    R = jnp.asarray(np.asarray(R_w_c, np.float64), jnp.float32)
    rng, i_best = _hit(world, o, R, rays.bearings, rays.valid)
    centre_rng = rng
    if rays.supersample > 1:
        centre_rng, _ = _hit(world, o, R, rays.centre_bearings, rays.centre_valid)
    return _shade_radiance(world, o, R, rays.bearings, rng, i_best, centre_rng,
                           supersample=rays.supersample), centre_rng


def surface_id(world: World, p_w: np.ndarray) -> np.ndarray:
    """(...,3) world points on faces -> (...) int ``box * 6 + face`` of the face each lies on
    (the nearest face plane of the innermost box containing it; host numpy, for tests)."""
    p = np.asarray(p_w, np.float32).reshape(-1, 3)
    lo, hi = np.asarray(world.lo), np.asarray(world.hi)
    dlo = np.abs(p[:, None, :] - lo[None])
    dhi = np.abs(p[:, None, :] - hi[None])
    inside = np.all((p[:, None, :] >= lo[None] - 1e-3) & (p[:, None, :] <= hi[None] + 1e-3), -1)
    dmin = np.minimum(dlo, dhi)  # (P,B,3)
    score = np.where(inside, dmin.min(-1), np.inf)
    b = score.argmin(1)
    ar = np.arange(p.shape[0])
    axis = dmin[ar, b].argmin(-1)
    side = (dhi[ar, b, axis] < dlo[ar, b, axis]).astype(np.int64)
    return (b * 6 + 2 * axis + side).reshape(np.shape(p_w)[:-1])


def surface_intensity(world: World, p_w: np.ndarray) -> np.ndarray:
    """Noise-free texture intensity in [0,1] of world points ``p_w`` (...,3) lying on a face
    (for tests: the photometric ground truth, independent of any view)."""
    p = np.asarray(p_w, np.float32).reshape(-1, 3)
    idx = surface_id(world, p)
    face = idx % 6
    axis = face // 2
    if world.tex_period is not None:
        p = wrap(p, np.asarray(world.tex_period)[idx // 6])
    u = np.where(axis == 0, p[:, 1], p[:, 0])
    v = np.where(axis == 2, p[:, 1], p[:, 2])
    tab = lambda a: jnp.asarray(np.asarray(a).reshape(-1)[idx])  # noqa: E731
    val = texture(jnp.asarray(u), jnp.asarray(v), tab(world.seed), tab(world.base), tab(world.contrast),
                  tab(world.freq), tab(world.checker))
    return np.asarray(val).reshape(np.shape(p_w)[:-1])
