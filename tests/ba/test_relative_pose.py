"""Relative pose factors: Monte-Carlo covariance; pose graphs against GTSAM's Levenberg-Marquardt."""

from __future__ import annotations

import gtsam
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np

from bamf_jax.ba import (
    BAState,
    PosePriors,
    RelPoseFactors,
    gtsam_to_jaxlie_information,
    relative_pose_factor,
    relative_pose_factors,
    solve_pose_graph,
)
from . import scene


def test_relative_pose_covariance_matches_monte_carlo():
    """Noise σ/√w per component with weights w: the empirical covariance of one GN step from the
    truth matches Cov = σ̂² H⁻¹ (σ̂² normalised by m − 6) within 10%."""
    rig = scene.make_rig(3)
    T = scene.poses(2, seed=7)
    d = scene.true_disps(rig, T, 3)
    pairs = [(0, 1, a, a) for a in range(3)] + [(1, 0, a, a) for a in range(3)] + [(0, 0, 0, 1)]
    f = scene.edges_for(rig, T, d, pairs)
    rng = np.random.default_rng(0)
    w = f.weight * jnp.asarray(rng.uniform(0.5, 2.0, f.weight.shape), jnp.float32)
    f = f.replace(weight=w)
    st = BAState.create(T, d)
    sigma, draws = 0.05, 1500
    noise = rng.standard_normal((draws,) + f.target.shape) * sigma / np.sqrt(np.maximum(np.asarray(w), 1e-9))
    T_true = jaxlie.SE3(T.wxyz_xyz[0]).inverse() @ jaxlie.SE3(T.wxyz_xyz[1])

    @jax.jit
    def one(nz):
        T_ij, cov, m = relative_pose_factor(rig, st, f.replace(target=f.target + nz), 0, 1)
        return (T_true.inverse() @ T_ij).log(), cov, m

    errs, covs, m = jax.lax.map(one, jnp.asarray(noise, jnp.float32), batch_size=250)
    emp = np.cov(np.asarray(errs, np.float64).T)
    pred = np.asarray(covs, np.float64).mean(0)
    rel = np.abs(np.diag(emp) - np.diag(pred)) / np.diag(pred)
    assert rel.max() < 0.10, rel
    # whitened: eigenvalues of pred^-1/2 emp pred^-1/2 near 1
    Li = np.linalg.inv(np.linalg.cholesky(pred))
    ev = np.linalg.eigvalsh(Li @ emp @ Li.T)
    assert 0.85 < ev.min() and ev.max() < 1.15, ev
    # the unnormalised formula (no division by m − 6) would overstate it m − 6 times
    assert int(m[0]) > 100


def test_relative_pose_factor_at_the_estimate():
    """``step=False``: the mean is the current estimate T_w_bi⁻¹ T_w_bj exactly, the covariance
    that of the stepped factor; the step moves a perturbed estimate towards the truth."""
    from bamf_jax.ba import relative_pose_factors_to

    rig = scene.make_rig(2)
    T = scene.poses(3, seed=3)
    d = scene.true_disps(rig, T, 2)
    pairs = [(0, j, a, a) for j in (1, 2) for a in range(2)] + [(j, 0, a, a) for j in (1, 2) for a in range(2)]
    f = scene.edges_for(rig, T, d, pairs)
    off = jaxlie.SE3.exp(jnp.asarray([0.01, -0.02, 0.005, 0.002, 0.001, -0.003], jnp.float32))
    Tp = jaxlie.SE3(T.wxyz_xyz.at[1].set((jaxlie.SE3(T.wxyz_xyz[1]) @ off).wxyz_xyz))
    st = BAState.create(Tp, d)
    js = jnp.asarray([1, 2])
    T_s, cov_s, m_s = relative_pose_factors_to(rig, st, f, 0, js)
    T_e, cov_e, m_e = relative_pose_factors_to(rig, st, f, 0, js, step=False)
    est = jaxlie.SE3(Tp.wxyz_xyz[0]).inverse() @ jaxlie.SE3(Tp.wxyz_xyz[1])
    np.testing.assert_allclose(np.asarray(T_e.wxyz_xyz[0]), np.asarray(est.wxyz_xyz), atol=1e-6)
    np.testing.assert_allclose(np.asarray(cov_e), np.asarray(cov_s), rtol=1e-6)
    assert np.array_equal(np.asarray(m_e), np.asarray(m_s))
    truth = jaxlie.SE3(T.wxyz_xyz[0]).inverse() @ jaxlie.SE3(T.wxyz_xyz[1])
    err = lambda X: float(np.linalg.norm((truth.inverse() @ X).log()))  # noqa: E731
    assert err(jaxlie.SE3(T_s.wxyz_xyz[0])) < 0.2 * err(est)


def test_factors_to_several_partners_use_each_partners_edges_only():
    """The batched factors of keyframe 0 to partners (1, 2, 3, 3) equal the single-partner
    factor (the Monte-Carlo-checked one) on that partner's edges alone: edges of both
    directions and camera pairs, a cross-camera edge within 0 and an edge 1→2 (not touching
    0) in the problem; a repeated partner (window padding) gets the same factor."""
    from bamf_jax.ba import relative_pose_factors_to

    rig = scene.make_rig(2)
    T = scene.poses(4, seed=3)
    d = scene.true_disps(rig, T, 2)
    pairs = ([(0, j, a, b) for j in (1, 2, 3) for a in range(2) for b in range(2)]
             + [(j, 0, a, a) for j in (1, 2) for a in range(2)] + [(1, 2, 0, 0), (0, 0, 0, 1)])
    f = scene.edges_for(rig, T, d, pairs)
    rng = np.random.default_rng(1)
    f = f.replace(target=f.target + jnp.asarray(rng.normal(0, 0.3, f.target.shape), jnp.float32),
                  weight=f.weight * jnp.asarray(rng.uniform(0.2, 2.0, f.weight.shape), jnp.float32))
    st = BAState.create(scene.rplus(T, jnp.asarray(rng.normal(0, 0.01, (4, 6)), jnp.float32)), d)
    T_b, cov_b, m_b = relative_pose_factors_to(rig, st, f, 0, jnp.asarray([1, 2, 3, 3]))
    for k, j in enumerate((1, 2, 3, 3)):
        own = ((f.ii == 0) & (f.jj == j)) | ((f.ii == j) & (f.jj == 0))
        T_1, cov_1, m_1 = relative_pose_factor(rig, st, f.replace(valid=f.valid & own), 0, j)
        assert int(m_b[k]) == int(m_1) > 100
        np.testing.assert_allclose(np.asarray(T_b.wxyz_xyz[k]), np.asarray(T_1.wxyz_xyz), atol=2e-6)
        np.testing.assert_allclose(np.asarray(cov_b[k]), np.asarray(cov_1), rtol=1e-4,
                                   atol=1e-4 * float(np.abs(np.asarray(cov_1)).max()))


def _to_gtsam(T: jaxlie.SE3) -> gtsam.Pose3:
    w, x, y, z = np.asarray(T.rotation().wxyz, np.float64)
    return gtsam.Pose3(gtsam.Rot3.Quaternion(w, x, y, z), np.asarray(T.translation(), np.float64))


def test_pose_graph_matches_gtsam_levenberg_marquardt():
    with jax.enable_x64(True):
        rng = np.random.default_rng(1)
        n = 6
        xi = np.zeros((n, 6))
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
        xi[:, 0], xi[:, 1], xi[:, 5] = 3 * np.cos(ang), 3 * np.sin(ang), ang
        truth = [jaxlie.SE3.exp(jnp.asarray(x)) for x in xi]
        edges = [(k, (k + 1) % n) for k in range(n)] + [(0, 3), (1, 4)]
        i, j, meas, info_g = [], [], [], []
        graph, init = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for a, b in edges:
            Tab = (truth[a].inverse() @ truth[b]) @ jaxlie.SE3.exp(jnp.asarray(0.05 * rng.standard_normal(6)))
            sig = np.concatenate([rng.uniform(0.02, 0.1, 3), rng.uniform(0.05, 0.2, 3)])  # [rot, trans]
            A = rng.standard_normal((6, 6)) * 0.3
            cov_g = np.diag(sig**2) + 0.2 * (A @ A.T) * np.outer(sig, sig)
            graph.add(gtsam.BetweenFactorPose3(a, b, _to_gtsam(Tab), gtsam.noiseModel.Gaussian.Covariance(cov_g)))
            i.append(a), j.append(b), meas.append(Tab.wxyz_xyz), info_g.append(np.linalg.inv(cov_g))
        prior_sig = np.full(6, 1e-3)
        graph.add(gtsam.PriorFactorPose3(0, _to_gtsam(truth[0]), gtsam.noiseModel.Diagonal.Sigmas(prior_sig)))
        init_T = [t @ jaxlie.SE3.exp(jnp.asarray(0.2 * rng.standard_normal(6))) for t in truth]
        for k in range(n):
            init.insert(k, _to_gtsam(init_T[k]))
        lmp = gtsam.LevenbergMarquardtParams()
        lmp.setMaxIterations(100), lmp.setRelativeErrorTol(1e-14), lmp.setAbsoluteErrorTol(1e-14)
        result = gtsam.LevenbergMarquardtOptimizer(graph, init, lmp).optimize()

        rel = RelPoseFactors.create(
            jnp.asarray(i), jnp.asarray(j), jaxlie.SE3(jnp.stack(meas)),
            jnp.asarray(gtsam_to_jaxlie_information(np.stack(info_g))),
        )
        pri = PosePriors.create(jnp.zeros(1, jnp.int32), jaxlie.SE3(truth[0].wxyz_xyz[None]),
                                jnp.asarray(np.diag(1 / prior_sig**2)[None]))
        T0 = jaxlie.SE3(jnp.stack([t.wxyz_xyz for t in init_T]))
        T_out, stats = solve_pose_graph(T0, rel, pri)
        assert int(stats.status) == 0
        for k in range(n):
            ref = result.atPose3(k)
            np.testing.assert_allclose(np.asarray(T_out.translation()[k]), ref.translation(), atol=1e-6)
            np.testing.assert_allclose(np.asarray(jaxlie.SE3(T_out.wxyz_xyz[k]).rotation().as_matrix()), ref.rotation().matrix(), atol=1e-6)
        # same optimum cost (GTSAM's error is ½ Σ whitened²)
        assert abs(float(stats.cost[-1]) - graph.error(result)) < 1e-8 * max(1.0, graph.error(result))


def test_relative_pose_factors_build_a_pose_graph():
    """Factors from exact reprojection edges reproduce the relative poses; solving the graph
    from perturbed poses returns to the truth."""
    rig = scene.make_rig(3)
    T = scene.poses(3)
    d = scene.true_disps(rig, T, 3)
    f = scene.edges_for(rig, T, d, scene.default_pairs(3, 3))
    st = BAState.create(T, d)
    rel = relative_pose_factors(rig, st, f, jnp.array([0, 1]), jnp.array([1, 2]))
    assert bool(jnp.all(rel.valid))
    T_ij = jax.vmap(lambda a, b: (a.inverse() @ b))(jaxlie.SE3(T.wxyz_xyz[:2]), jaxlie.SE3(T.wxyz_xyz[1:]))
    np.testing.assert_allclose(np.asarray(rel.T_ij.wxyz_xyz), np.asarray(T_ij.wxyz_xyz), atol=1e-5)
    T0 = scene.rplus(T, jnp.asarray(np.r_[np.zeros((1, 6)), 0.05 * np.ones((2, 6))], jnp.float32))
    T_out, stats = solve_pose_graph(T0, rel, pose_fixed=jnp.array([True, False, False]))
    np.testing.assert_allclose(np.asarray(T_out.translation()), np.asarray(T.translation()), atol=1e-4)
