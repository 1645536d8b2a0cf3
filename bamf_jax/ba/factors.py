"""Factor arrays of fixed capacity with validity masks (padding slots have ``valid = False``).

All index arrays are traced (changing which keyframes an edge connects does not recompile);
capacities (E, K_imu, K_rel, K_prior) and the depth-map grid are static.
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np


@flax.struct.dataclass
class ReprojFactors:
    """Dense reprojection edges (BAMF-SLAM eq. 1–2): pixels of depth map (ii, ca) → camera cb of jj.

    * ``ii, jj`` (E,) int32 keyframe slots; ``ca, cb`` (E,) int32 rig cameras. The depth map of
      an edge is ``disps[ii, ca]``, so depth cameras are rig cameras ``0..C-1``.
      Mono edges: ``ii != jj, ca == cb``; cross-camera/stereo: ``ii == jj, ca != cb`` (through
      the extrinsics); mixed ``ii != jj, ca != cb`` is allowed too. Several depth maps per
      keyframe (multi-reprojection) are just edges with different ``ca``.
    * ``target`` (E, h, w, 2) target pixel coordinates in camera cb of jj (DROID ``target``).
    * ``weight`` (E, h, w, 2) confidences ≥ 0 per residual component (DROID ``weight``).
    * ``valid`` (E,) bool; invalid (padding) edges contribute exactly nothing.
    """

    ii: jax.Array
    jj: jax.Array
    ca: jax.Array
    cb: jax.Array
    target: jax.Array
    weight: jax.Array
    valid: jax.Array

    @classmethod
    def create(cls, ii, jj, ca, cb, target, weight, valid=None) -> "ReprojFactors":
        ii, jj, ca, cb = (jnp.asarray(x, jnp.int32) for x in (ii, jj, ca, cb))
        target = jnp.asarray(target)
        weight = jnp.asarray(weight, target.dtype)
        e = ii.shape[0]
        for name, x in (("jj", jj), ("ca", ca), ("cb", cb)):
            if x.shape != (e,):
                raise ValueError(f"ReprojFactors.create: {name} must have shape ({e},), got {x.shape}")
        if target.ndim != 4 or target.shape[0] != e or target.shape[-1] != 2:
            raise ValueError(f"ReprojFactors.create: target must be (E={e}, h, w, 2), got {target.shape}")
        if weight.shape != target.shape:
            raise ValueError(f"ReprojFactors.create: weight must have shape {target.shape}, got {weight.shape}")
        valid = jnp.ones((e,), bool) if valid is None else jnp.asarray(valid, bool)
        if valid.shape != (e,):
            raise ValueError(f"ReprojFactors.create: valid must have shape ({e},), got {valid.shape}")
        return cls(ii=ii, jj=jj, ca=ca, cb=cb, target=target, weight=weight, valid=valid)

    @property
    def capacity(self) -> int:
        return int(self.ii.shape[0])

    def padded(self, capacity: int) -> "ReprojFactors":
        """The same edges in ``capacity`` slots (host side); new slots are invalid."""
        e = self.capacity
        if capacity < e:
            raise ValueError(f"ReprojFactors.padded: capacity {capacity} < {e} edges")
        pad = capacity - e

        def p(x):
            return jnp.concatenate([x, jnp.zeros((pad,) + x.shape[1:], x.dtype)])

        return jax.tree.map(p, self)


@flax.struct.dataclass
class ImuFactors:
    """IMU preintegration factors between keyframe slots ``i`` and ``j`` (Forster et al. 2017).

    * ``i, j`` (K,) int32; ``pim`` a stacked ``bamf_jax.imu.Preintegrated`` with leading axis K;
      ``valid`` (K,) bool; ``gravity_w`` (3,) gravity in the world frame.
    """

    i: jax.Array
    j: jax.Array
    pim: Any
    valid: jax.Array
    gravity_w: jax.Array

    @classmethod
    def create(cls, i, j, pim, valid=None, gravity_w=(0.0, 0.0, -9.81)) -> "ImuFactors":
        i, j = jnp.asarray(i, jnp.int32), jnp.asarray(j, jnp.int32)
        k = i.shape[0]
        if j.shape != (k,):
            raise ValueError(f"ImuFactors.create: j must have shape ({k},), got {j.shape}")
        valid = jnp.ones((k,), bool) if valid is None else jnp.asarray(valid, bool)
        return cls(i=i, j=j, pim=pim, valid=valid, gravity_w=jnp.asarray(gravity_w, jnp.float32))


@flax.struct.dataclass
class RelPoseFactors:
    """Relative pose factors ``r = Log(T_ij⁻¹ · T_w_bi⁻¹ T_w_bj)`` (GTSAM BetweenFactorPose3).

    * ``i, j`` (K,) int32; ``T_ij`` SE3 (K,) measured body-j-in-body-i pose;
      ``information`` (K, 6, 6) in jaxlie tangent order [v, ω] (GTSAM's is [ω, v]: permute);
      ``valid`` (K,) bool.
    """

    i: jax.Array
    j: jax.Array
    T_ij: jaxlie.SE3
    information: jax.Array
    valid: jax.Array

    @classmethod
    def create(cls, i, j, T_ij, information, valid=None) -> "RelPoseFactors":
        i, j = jnp.asarray(i, jnp.int32), jnp.asarray(j, jnp.int32)
        k = i.shape[0]
        info = jnp.asarray(information)
        if info.shape != (k, 6, 6):
            raise ValueError(f"RelPoseFactors.create: information must be ({k}, 6, 6), got {info.shape}")
        if T_ij.wxyz_xyz.shape != (k, 7):
            raise ValueError(f"RelPoseFactors.create: T_ij must have batch shape ({k},), got {T_ij.wxyz_xyz.shape[:-1]}")
        valid = jnp.ones((k,), bool) if valid is None else jnp.asarray(valid, bool)
        return cls(i=i, j=j, T_ij=T_ij, information=info, valid=valid)


@flax.struct.dataclass
class PosePriors:
    """Pose priors ``r = Log(T⁻¹ · T_w_bi)`` (GTSAM PriorFactorPose3), information in [v, ω]."""

    i: jax.Array
    T: jaxlie.SE3
    information: jax.Array
    valid: jax.Array

    @classmethod
    def create(cls, i, T, information, valid=None) -> "PosePriors":
        i = jnp.asarray(i, jnp.int32)
        k = i.shape[0]
        info = jnp.asarray(information)
        if info.shape != (k, 6, 6):
            raise ValueError(f"PosePriors.create: information must be ({k}, 6, 6), got {info.shape}")
        if T.wxyz_xyz.shape != (k, 7):
            raise ValueError(f"PosePriors.create: T must have batch shape ({k},), got {T.wxyz_xyz.shape[:-1]}")
        valid = jnp.ones((k,), bool) if valid is None else jnp.asarray(valid, bool)
        return cls(i=i, T=T, information=info, valid=valid)


@flax.struct.dataclass
class Factors:
    """All factors of one BA problem. A ``None`` member is absent (a different, static structure).

    ``eta`` (N, C, h, w): per-pixel inverse-depth damping (DROID's GraphAgg ``eta``; the
    frontend passes ``0.2·eta_net``, droid_spec §d.4). ``None`` means zero; ``BAConfig.eta_eps``
    (1e-7, DROID ``geom/ba.py`` L91) is always added.

    ``disp_info`` (N, C, h, w) ≥ 0: the information (1/σ², in the BA's whitened units, e.g.
    ``BAStats.disp_information`` of the solve that estimated it) of each inverse depth of the
    depth maps held fixed (``state.disp_fixed``); ignored for free ones. A fixed depth is then
    treated as uncertain (errors in variables): each pixel's weights are scaled by
    I / (I + Σ_c w_c J_z,c²), the isotropic bound of the marginal of a depth with prior
    information I, so a depth that was never observed with parallax (I ≈ 0) no longer pulls
    the poses. ``None``: fixed depths are exact (DROID).
    """

    reproj: ReprojFactors | None = None
    imu: ImuFactors | None = None
    relpose: RelPoseFactors | None = None
    priors: PosePriors | None = None
    eta: jax.Array | None = None
    disp_info: jax.Array | None = None


def gtsam_to_jaxlie_information(info_rot_trans: np.ndarray) -> np.ndarray:
    """(…, 6, 6) information in GTSAM's [ω, v] order -> jaxlie's [v, ω] order."""
    perm = np.array([3, 4, 5, 0, 1, 2])
    info = np.asarray(info_rot_trans)
    return info[..., perm, :][..., :, perm]
