"""The backend's pieces against independent references: the χ² gate and the chain covariance
against Monte-Carlo draws, the quantile against scipy, the semi-pose-graph BA against GTSAM
(relative-pose factors of non-consecutive pairs) and against the dense normal equations (with
loop reprojection edges and free depths), and the store's change of world."""

from __future__ import annotations

import gtsam
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bamf_jax.backend import loops as L
from bamf_jax.backend.pgo import optimize
from bamf_jax.backend.store import KeyframeStore
from bamf_jax.ba import gtsam_to_jaxlie_information
from bamf_jax.geometry import host_se3
from bamf_jax.slam import gauge as G
from tests.ba import scene


def _random_chain(rng, n):
    chain = []
    for _ in range(n):
        T = host_se3.exp(np.concatenate([rng.uniform(-0.5, 0.5, 3), rng.uniform(-0.3, 0.3, 3)]))
        A = rng.standard_normal((6, 6))
        S = 1e-4 * (A @ A.T + 0.5 * np.eye(6))
        chain.append((T, S))
    return chain


def _product(Ts):
    out = np.array([1.0, 0, 0, 0, 0, 0, 0])
    for T in Ts:
        out = host_se3.compose(out, T)
    return out


def test_chain_covariance_and_gate_against_monte_carlo():
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        chain = _random_chain(rng, 5)
        T_true = _product([T for T, _ in chain])
        cov = L.chain_covariance(chain)
        draws, errs = 3000, []
        for _ in range(draws):
            Ts = [host_se3.compose(T, host_se3.exp(rng.multivariate_normal(np.zeros(6), S))) for T, S in chain]
            errs.append(host_se3.log(host_se3.compose(host_se3.inverse(T_true), _product(Ts))))
        errs = np.asarray(errs)
        emp = np.cov(errs.T)
        # first-order propagation vs the sampled covariance (3000 draws: ~3% sampling error)
        np.testing.assert_allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(cov)), rtol=0.06)
        # the gate accepts a loop drawn from the graph's covariance with its stated probability
        for prob in (0.9, 0.99):
            acc = np.mean([L.gate(T_true, host_se3.compose(T_true, host_se3.exp(e)), cov, np.zeros((6, 6)), 1.0, prob)[0] for e in errs])
            assert abs(acc - prob) < 3 * np.sqrt(prob * (1 - prob) / draws) + 0.01, (prob, acc)
        # and rejects a loop 10 sigma off
        off = 10 * np.sqrt(np.diag(cov)) * np.array([1, 0, 0, 0, 0, 0])
        assert not L.gate(T_true, host_se3.compose(T_true, host_se3.exp(off)), cov, np.zeros((6, 6)), 1.0, 0.999)[0]


def test_gate_with_a_drift_that_grows_with_the_distance():
    """A chain whose scale drifts (every link's translation 3% long, a systematic error the
    per-factor covariances do not describe): the κ-inflated gate alone rejects the right loop;
    with the drift term it accepts it, and a loop that is wrong by a twin room's offset (5 m)
    over the same chain is still rejected. The drift term's acceptance rate under its own
    model matches the stated probability (Monte Carlo)."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(1)
        links = [np.concatenate([[1.0, 0, 0, 0], [0.4, *rng.uniform(-0.1, 0.1, 2)]]) for _ in range(40)]  # 16 m along x
        cov_k = np.diag([1e-6] * 3 + [1e-7] * 3)
        chain = [(host_se3.compose(T, host_se3.exp(np.zeros(6))), cov_k) for T in links]
        T_true = _product([T for T, _ in chain])
        drifted = [(np.concatenate([T[:4], 1.03 * T[4:]]), S) for T, S in chain]
        T_graph = _product([T for T, _ in drifted])
        length = L.chain_length(drifted)
        cov = L.chain_covariance(drifted)
        assert abs(length - 1.03 * sum(np.linalg.norm(T[4:]) for T in links)) < 1e-9
        assert not L.gate(T_graph, T_true, cov, np.zeros((6, 6)), 100.0, 0.999)[0]
        D = L.drift_covariance(length, 0.03, 0.002)
        np.testing.assert_allclose(np.sqrt(np.diag(D)), [0.03 * length] * 3 + [0.002 * length] * 3)
        assert L.gate(T_graph, T_true, cov, np.zeros((6, 6)), 100.0, 0.999, D)[0]
        twin = host_se3.compose(T_true, np.array([1.0, 0, 0, 0, 5.12, 0, 0]))
        assert not L.gate(T_graph, twin, cov, np.zeros((6, 6)), 100.0, 0.999, D)[0]
        draws = 4000
        e = rng.multivariate_normal(np.zeros(6), D + 100.0 * cov, draws)
        acc = np.mean([L.gate(T_graph, host_se3.compose(T_graph, host_se3.exp(x)), cov, np.zeros((6, 6)), 100.0, 0.9, D)[0]
                       for x in e])
        assert abs(acc - 0.9) < 3 * np.sqrt(0.9 * 0.1 / draws) + 0.01, acc


def test_chi2_quantile_matches_scipy():
    from scipy.stats import chi2

    for p in (0.9, 0.95, 0.99, 0.999):
        assert abs(L.chi2_quantile(p) - chi2.ppf(p, 6)) < 0.015 * chi2.ppf(p, 6)


def _to_gtsam(T):
    return gtsam.Pose3(gtsam.Rot3.Quaternion(*T[:4]), T[4:])


@pytest.mark.parametrize("solver", ["pcg", "cholesky"])
def test_semi_pose_graph_matches_gtsam_with_non_consecutive_factors(solver):
    rng = np.random.default_rng(3)
    n = 7
    ang = np.linspace(0, 1.5 * np.pi, n)
    truth = [host_se3.exp([2 * np.cos(a), 2 * np.sin(a), 0.1 * np.sin(3 * a), 0.05 * a, -0.02 * a, a]) for a in ang]
    pairs = [(k, k + 1) for k in range(n - 1)] + [(0, 3), (1, 5), (2, 6), (0, 6)]
    rel = []
    graph, init = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for a, b in pairs:
        T_ab = host_se3.compose(host_se3.compose(host_se3.inverse(truth[a]), truth[b]), host_se3.exp(0.02 * rng.standard_normal(6)))
        sig = np.concatenate([rng.uniform(0.01, 0.03, 3), rng.uniform(0.02, 0.05, 3)])  # GTSAM order [ω, v]
        A = rng.standard_normal((6, 6)) * 0.2
        cov_g = np.diag(sig**2) + 0.2 * (A @ A.T) * np.outer(sig, sig)
        graph.add(gtsam.BetweenFactorPose3(a, b, _to_gtsam(T_ab), gtsam.noiseModel.Gaussian.Covariance(cov_g)))
        info = gtsam_to_jaxlie_information(np.linalg.inv(cov_g))
        rel.append((a, b, T_ab, np.linalg.inv(info)))
    graph.add(gtsam.NonlinearEqualityPose3(0, _to_gtsam(truth[0])))
    start = [truth[0]] + [host_se3.compose(t, host_se3.exp(0.05 * rng.standard_normal(6))) for t in truth[1:]]
    for k in range(n):
        init.insert(k, _to_gtsam(start[k]))
    lmp = gtsam.LevenbergMarquardtParams()
    lmp.setMaxIterations(100), lmp.setRelativeErrorTol(1e-14), lmp.setAbsoluteErrorTol(1e-14)
    ref = gtsam.LevenbergMarquardtOptimizer(graph, init, lmp).optimize()
    rig = scene.make_rig(1)
    out = optimize(rig, np.stack(start), np.ones((n, 1, scene.H, scene.W), np.float32), rel, None, iters=8,
                   linear_solver=solver)
    assert out["status"] == 0
    np.testing.assert_array_equal(out["T_w_b"][0], np.asarray(start[0], np.float32).astype(np.float64))  # gauge
    for k in range(n):
        np.testing.assert_allclose(out["T_w_b"][k, 4:], ref.atPose3(k).translation(), atol=2e-4)
        np.testing.assert_allclose(host_se3.quat_to_matrix(out["T_w_b"][k, :4]), ref.atPose3(k).rotation().matrix(), atol=2e-4)


def test_semi_pose_graph_schur_equals_dense_normal_equations():
    """Relative poses + loop reprojection edges with free depths: the Schur path and the dense
    normal equations take the same steps."""
    rig = scene.make_rig(2)
    n = 5
    T = scene.poses(n, seed=2)
    disps = scene.true_disps(rig, T, 2)
    edges = scene.edges_for(rig, T, disps, [(0, 4, 0, 0), (4, 0, 0, 0), (0, 4, 1, 1), (4, 0, 1, 1)])
    Tn = np.asarray(T.wxyz_xyz, np.float64)
    rng = np.random.default_rng(1)
    rel = []
    for k in range(n - 1):
        T_ab = host_se3.compose(host_se3.compose(host_se3.inverse(Tn[k]), Tn[k + 1]), host_se3.exp(0.01 * rng.standard_normal(6)))
        rel.append((k, k + 1, T_ab, 1e-4 * np.eye(6)))
    start = np.stack([Tn[0]] + [host_se3.compose(t, host_se3.exp(0.02 * rng.standard_normal(6))) for t in Tn[1:]])
    d0 = np.asarray(disps) * (1 + 0.05 * rng.standard_normal(np.asarray(disps).shape)).astype(np.float32)
    loop = dict(ii=np.asarray(edges.ii), jj=np.asarray(edges.jj), ca=np.asarray(edges.ca), cb=np.asarray(edges.cb),
                target=np.asarray(edges.target), weight=np.asarray(edges.weight) * 1e3)
    a = optimize(rig, start, d0, rel, loop, iters=3)  # pcg on the Schur complement
    b = optimize(rig, start, d0, rel, loop, iters=3, dense=True)
    c = optimize(rig, start, d0, rel, loop, iters=3, linear_solver="cholesky")
    np.testing.assert_allclose(a["T_w_b"], c["T_w_b"], atol=2e-5)
    assert a["status"] == 0 and b["status"] == 0
    np.testing.assert_allclose(a["T_w_b"], b["T_w_b"], atol=2e-5)
    np.testing.assert_allclose(a["disps"], b["disps"], rtol=1e-3, atol=1e-4)
    # the loop keyframes' depths moved, the others stayed
    assert not np.allclose(a["disps"][0], d0[0]) and np.array_equal(a["disps"][2], d0[2])
    assert a["cost"][-1] < 0.01 * a["cost"][0]


def _record(key, T, s, R_wxyz, t, rng):
    return {"key": key, "T_w_b": T, "disps": rng.uniform(0.2, 1.0, (1, 2, 3)).astype(np.float32),
            "conf": np.ones((1, 2, 3), np.float32), "images": np.zeros((1, 16, 24), np.uint8), "rel_valid": np.array([True, False]),
            "rel_key_j": np.array([key + 1, -1]), "rel_T": np.array([[1.0, 0, 0, 0, 0.1, 0, 0]] * 2),
            "rel_cov": np.stack([np.eye(6) * 1e-4] * 2), "rel_m": np.array([10, 0]),
            "gauge_scale": s, "gauge_R": R_wxyz, "gauge_t": t}


def test_store_moves_records_into_its_world():
    rng = np.random.default_rng(0)
    st = KeyframeStore(1, 2, 3, 1, 16, 24, capacity=1)
    I = np.array([1.0, 0, 0, 0])
    T0 = host_se3.exp([0.3, -0.2, 0.1, 0.1, 0.2, -0.3])
    st.add(_record(0, T0, 1.0, I, np.zeros(3), rng))  # emitted in the identity gauge
    g = (2.0, host_se3.matrix_to_quat(host_se3.quat_to_matrix(host_se3.exp([0, 0, 0, 0, 0, 0.7])[:4])), np.array([1.0, 2.0, 3.0]))
    st.sync(g)  # the frontend's world changed (e.g. IMU initialisation): the store follows
    r1 = _record(1, T0, *g, rng)  # emitted in the new world already
    st.add(r1)  # grows past capacity 1
    expected0 = G.correct_pose(T0, *G.relative_correction(g, (1.0, I, np.zeros(3))))
    np.testing.assert_allclose(st.T_w_b[0], expected0, atol=1e-12)
    np.testing.assert_allclose(st.T_w_b[1], T0, atol=1e-12)
    assert st.factors[0].T_ij[4] == pytest.approx(0.2) and st.factors[1].T_ij[4] == pytest.approx(0.1)
    assert st.factors[0].cov[0, 0] == pytest.approx(4e-4) and st.factors[0].cov[5, 5] == pytest.approx(1e-4)
    assert st.bytes_per_keyframe() > 16 * 24 and st.nbytes() < 2 * st.bytes_per_keyframe() + 1000
    with pytest.raises(ValueError, match="twice"):
        st.add(r1)


def _constant_velocity(t):
    """A walk along x at 1.2 m/s, heading and attitude constant: no acceleration at all."""
    t = np.asarray(t, np.float64)
    p = np.stack([1.2 * t, 0.0 * t, 1.4 + 0.0 * t], -1)
    return np.broadcast_to(np.eye(3), (t.shape[0], 3, 3)).copy(), p


def _imu_gap_problem(motion=None):
    """Exact synthetic ground truth: IMU samples of a C2 figure-eight (or ``motion``: a pose
    function of time), noise-free, preintegrated between 12 keyframes 0.5 s apart;
    relative-pose factors on every link but 5 -> 6 (a 0.5 s blackout); the keyframes after the
    gap start 0.4 m and 0.2 rad off."""
    from bamf_jax.imu import ImuNoise, preintegrate
    from bamf_jax.sim.imu import synthesize_imu
    from bamf_jax.sim.rigs import load_rig
    from bamf_jax.sim.trajectory import SplineTrajectory, parametric_motion

    calib = load_rig("tumvi")
    if motion is None:
        motion = parametric_motion("figure8", (0, 0, 1.4), (2.0, 1.5, 1.0), R_v_b=np.eye(3))
    spline = SplineTrajectory.from_function(motion, 6.5, 0.1)
    imu_ts = np.arange(0, int(6.2e9), int(5e6), dtype=np.int64)
    syn = synthesize_imu(spline, imu_ts, 0, calib.imu, noise=False)
    t_s = imu_ts * 1e-9
    tk = np.arange(12) * 0.5
    st = spline.evaluate(tk)
    truth = np.stack([np.concatenate([host_se3.matrix_to_quat(R), p]) for R, p in zip(st.R_w_b, st.p_w)])
    noise = ImuNoise(*(jnp.asarray(getattr(calib.imu, k), jnp.float32) for k in (
        "gyro_noise_density", "accel_noise_density", "gyro_random_walk", "accel_random_walk")))
    links = []
    for k in range(11):
        sel = (t_s >= tk[k] - 0.01) & (t_s <= tk[k + 1] + 0.01)
        pim = preintegrate(jnp.asarray(t_s[sel] - tk[k], jnp.float32), jnp.asarray(syn.measured.gyro[sel], jnp.float32),
                           jnp.asarray(syn.measured.accel[sel], jnp.float32), jnp.ones(int(sel.sum()), bool), 0.0,
                           float(tk[k + 1] - tk[k]), jnp.zeros(6), noise, rule="midpoint")
        links.append((k, k + 1, jax.tree.map(np.asarray, pim)))
    rel = [(k, k + 1, host_se3.compose(host_se3.inverse(truth[k]), truth[k + 1]), np.diag([1e-6] * 3 + [1e-6] * 3))
           for k in range(11) if k != 5]
    off = host_se3.exp([0.4, -0.3, 0.0, 0.0, 0.0, 0.2])
    start = np.stack([truth[k] if k <= 5 else host_se3.compose(off, truth[k]) for k in range(12)])
    return truth, st.v_w, links, rel, start


def test_semi_pose_graph_imu_factors_bridge_a_gap():
    """Without IMU factors the BA cannot move the keyframes after the gap (the graph is
    disconnected); with them it puts every keyframe back on the truth."""
    truth, v, links, rel, start = _imu_gap_problem()
    # the gate's IMU link across the gap: the true relative pose, covariance in [v, ω] order
    T_56, cov = L.imu_relative_pose(truth[5], v[5], links[5][2], 9.81, 0.1, 0.05, 0.005)
    e = host_se3.log(host_se3.compose(host_se3.inverse(host_se3.compose(host_se3.inverse(truth[5]), truth[6])), T_56))
    assert np.linalg.norm(e[:3]) < 2e-3 and np.linalg.norm(e[3:]) < 1e-3, e
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    np.testing.assert_allclose(np.diag(cov)[:3], (0.1 * 0.5) ** 2 + (0.5 * 0.05 * 0.25) ** 2, rtol=0.05)
    np.testing.assert_allclose(np.diag(cov)[3:], (0.005 * 0.5) ** 2, rtol=0.2)
    rig = scene.make_rig(1)
    D = np.ones((12, 1, scene.H, scene.W), np.float32)
    imu = dict(links=links, v=v, bias=np.zeros((12, 6)), gravity=9.81)
    without = optimize(rig, start, D, rel, None, iters=6)
    with_imu = optimize(rig, start, D, rel, None, iters=6, imu=imu)
    err = lambda T: np.linalg.norm(T[:, 4:] - truth[:, 4:], axis=1)  # noqa: E731
    assert err(without["T_w_b"])[6:].min() > 0.3  # nothing links them to the rest
    assert with_imu["status"] == 0 and err(with_imu["T_w_b"]).max() < 0.01, err(with_imu["T_w_b"])
    np.testing.assert_allclose(with_imu["v"], v, atol=0.02)


@pytest.mark.parametrize("mode", ["gaps", "none"])
def test_backend_uses_imu_factors_on_links_without_a_relative_pose_factor(mode):
    """The backend's default takes the IMU factor only where the frontend left no relative-pose
    factor (the gap), and that alone reconnects the graph."""
    from bamf_jax.backend import Backend, BackendConfig
    from tests.backend import twin_scene as TS

    truth, v, links, rel, start = _imu_gap_problem()
    bk = Backend(BackendConfig(retrieval=False, imu_factors=mode), TS.build_rig(), 1, 8, 8, inertial=True)
    h, w = bk.store.h, bk.store.w
    by_i = {i: T for i, _, T, _ in rel}
    for k in range(12):
        has = k in by_i
        bk.store.add({"key": k, "T_w_b": start[k], "v": v[k], "bias": np.zeros(6), "disps": np.ones((1, h, w)),
                      "conf": np.ones((1, h, w)), "images": np.zeros((bk.store.cams, bk.store.H, bk.store.W), np.uint8),
                      "gauge_scale": 1.0, "gauge_R": np.array([1.0, 0, 0, 0]), "gauge_t": np.zeros(3),
                      "rel_valid": np.array([has]), "rel_key_j": np.array([k + 1]),
                      "rel_T": (by_i[k] if has else np.array([1.0, 0, 0, 0, 0, 0, 0]))[None],
                      "rel_cov": np.diag([1e-6] * 6)[None], "rel_m": np.array([1000]),
                      "pim": links[min(k, 10)][2], "pim_valid": k < 11, "pim_key_j": k + 1})
    bk._run_ba(6, "periodic")  # the online calls (the final one takes every link: final_scale)
    call = bk.calls[-1]
    err = np.linalg.norm(bk.store.T_w_b[:, 4:] - truth[:, 4:], axis=1)
    if mode == "gaps":
        assert call["imu_factors"] == 1 and err.max() < 0.02, err
    else:
        assert call["imu_factors"] == 0 and err[6:].min() > 0.3


def test_factor_cov_scale_inflates_every_dense_flow_factor_alike():
    """``factor_cov_scale`` multiplies the covariance of every relative-pose factor (odometry and
    loops) and divides the loop edges' weights by the same number; the IMU factors keep theirs."""
    from bamf_jax.backend import Backend, BackendConfig
    from bamf_jax.backend.backend import Loop
    from tests.backend import twin_scene as TS

    truth, v, links, rel, start = _imu_gap_problem()
    out = {}
    for c in (1.0, 100.0):
        bk = Backend(BackendConfig(retrieval=False, factor_cov_scale=c, loop_edge_capacity=2), TS.build_rig(), 1, 8, 8,
                     inertial=True)
        h, w = bk.store.h, bk.store.w
        for k in range(12):
            bk.store.add({"key": k, "T_w_b": start[k], "v": v[k], "bias": np.zeros(6), "disps": np.ones((1, h, w)),
                          "conf": np.ones((1, h, w)), "images": np.zeros((bk.store.cams, bk.store.H, bk.store.W), np.uint8),
                          "gauge_scale": 1.0, "gauge_R": np.array([1.0, 0, 0, 0]), "gauge_t": np.zeros(3),
                          "rel_valid": np.array([k < 11]), "rel_key_j": np.array([k + 1]),
                          "rel_T": truth[:1], "rel_cov": np.diag([1e-6] * 3 + [2e-6] * 3)[None], "rel_m": np.array([1000]),
                          "pim": links[min(k, 10)][2], "pim_valid": k < 11, "pim_key_j": k + 1})
        edges = dict(ii=np.array([0, 9]), jj=np.array([9, 0]), ca=np.zeros(2, np.int32), cb=np.zeros(2, np.int32),
                     target=np.zeros((2, h, w, 2), np.float32), weight=np.ones((2, h, w, 2), np.float32))
        for a in (0, 1):  # the newer loop enters as edges (capacity 2), the older as a relative pose
            bk.loops.append(Loop(a, 9, 1.0, 1.0, 0.1, 1.0, truth[0], np.diag([4e-6] * 6), 0.25, edges))
        out[c] = bk._problem()
    (rel1, e1), (rel100, e100) = out[1.0], out[100.0]
    assert len(rel1) == len(rel100) == 12  # 11 odometry + the older loop
    for (i, j, T, cov1), (i2, j2, T2, cov100) in zip(rel1, rel100):
        assert (i, j) == (i2, j2) and np.array_equal(T, T2)
        np.testing.assert_allclose(cov100, 100.0 * cov1)
    np.testing.assert_allclose(e1["weight"], 4.0)  # 1 / σ̂² = 1 / 0.25
    np.testing.assert_allclose(e100["weight"], 0.04)


@pytest.mark.parametrize("inertial", [False, True])
def test_finish_moves_the_window_rigidly_with_the_newest_stored_keyframe(inertial):
    """The final BA optimises the stored keyframes; the keyframes still in the window (no
    relative-pose factors among themselves yet) follow the newest stored one's correction
    rigidly (yaw only in VIO), whatever factors older keyframes hold to them."""
    from types import SimpleNamespace

    from bamf_jax.backend import Backend, BackendConfig
    from tests.backend import twin_scene as TS

    truth, v, links, _, _ = _imu_gap_problem()
    yaw = host_se3.exp([0.3, -0.2, 0.1, 0.0, 0.0, 0.25])  # the whole tail off by one rigid (yaw) motion
    off = yaw if inertial else host_se3.compose(yaw, host_se3.exp([0, 0, 0, 0.05, -0.04, 0]))
    start = np.stack([truth[0]] + [host_se3.compose(off, truth[k]) for k in range(1, 12)])
    bk = Backend(BackendConfig(retrieval=False, imu_factors="none"), TS.build_rig(), 1, 8, 8, inertial=inertial)
    h, w = bk.store.h, bk.store.w
    R_off = host_se3.quat_to_matrix(off[:4])

    def record(k):
        T_ij = host_se3.compose(host_se3.inverse(truth[k]), truth[k + 1]) if k < 11 else truth[0]
        if k == 7:  # a factor of the newest stored keyframe to a window member, and a wrong one
            T_ij = host_se3.compose(T_ij, host_se3.exp([0.2, 0.0, 0.0, 0.0, 0.0, 0.1]))
        return {"key": k, "T_w_b": start[k], "v": R_off @ v[k], "bias": np.zeros(6), "disps": np.ones((1, h, w)),
                "conf": np.ones((1, h, w)), "images": np.zeros((bk.store.cams, bk.store.H, bk.store.W), np.uint8),
                "gauge_scale": 1.0, "gauge_R": np.array([1.0, 0, 0, 0]), "gauge_t": np.zeros(3),
                "rel_valid": np.array([k < 11]), "rel_key_j": np.array([k + 1]), "rel_T": T_ij[None],
                "rel_cov": np.diag([1e-6] * 6)[None], "rel_m": np.array([1000]),
                "pim": links[min(k, 10)][2], "pim_valid": False, "pim_key_j": k + 1}

    for k in range(8):
        bk.store.add(record(k))
    state = SimpleNamespace(gauge_scale=1.0, gauge_R=np.array([1.0, 0, 0, 0]), gauge_t=np.zeros(3))
    bk.finish([record(k) for k in range(8, 12)], state)
    assert bk.calls[-1]["kind"] == "final" and bk.calls[-1]["keyframes"] == 8  # the window is no variable
    P = bk.poses()
    for k in range(12):  # stored: back on the truth; the window: moved with keyframe 7, so there too
        np.testing.assert_allclose(P[k][4:], truth[k][4:], atol=2e-3, err_msg=f"keyframe {k}")
    def rel(A, B):  # B in A's frame, as a matrix
        return host_se3.to_matrix(host_se3.compose(host_se3.inverse(A), B))

    for k in range(8, 12):  # its shape exactly as the frontend left it
        np.testing.assert_allclose(rel(P[8], P[k]), rel(start[8], start[k]), atol=1e-12)
    np.testing.assert_allclose(bk.store.v[8:], v[8:], atol=2e-3)


def _all_links(truth):
    return [(k, k + 1, host_se3.compose(host_se3.inverse(truth[k]), truth[k + 1]), np.diag([1e-6] * 6)) for k in range(11)]


def test_scale_marginal_variance_matches_the_profile_cost():
    """The scale's marginal standard deviation the final optimisation reports (one extra linear
    solve on the Schur complement) equals the curvature of the profile cost, J(s) = the optimum
    of every other variable with the scale held at s, measured by re-optimising at 1 ± δ:
    σ² = δ² / (J(1+δ) + J(1−δ) − 2 J(1)), on exact data (figure-eight, noise-free IMU)."""
    truth, v, links, _, _ = _imu_gap_problem()
    rig = scene.make_rig(1)
    D = np.ones((12, 1, scene.H, scene.W), np.float32)
    imu = dict(links=links, v=v, bias=np.zeros((12, 6)), gravity=9.81)
    rel = _all_links(truth)
    free = optimize(rig, truth, D, rel, None, iters=4, imu=imu, free_scale=True, linear_solver="cholesky")
    pcg = optimize(rig, truth, D, rel, None, iters=4, imu=imu, free_scale=True)
    assert abs(free["scale"] - 1.0) < 1e-3 and np.isfinite(free["scale_sigma"]) and free["scale_sigma"] > 0
    np.testing.assert_allclose(pcg["scale_sigma"], free["scale_sigma"], rtol=0.02)
    d = 0.01
    J = {s: optimize(rig, truth, D, rel, None, iters=10, imu=imu, scale=s, linear_solver="cholesky")["cost"][-1]
         for s in (1.0 - d, 1.0, 1.0 + d)}
    ref = d / np.sqrt(J[1.0 + d] + J[1.0 - d] - 2 * J[1.0])
    np.testing.assert_allclose(free["scale_sigma"], ref, rtol=0.05)
    held = optimize(rig, truth, D, rel, None, iters=2, imu=imu)
    assert held["scale"] == 1.0 and held["scale_sigma"] == 0.0


def test_final_optimisation_in_chunks_is_one_program_and_the_same_solution():
    """The final optimisation's 8 iterations as two calls of the online program's 4
    (``chunk_iters``): the same poses, scale, its σ and costs as one 8-iteration program, and no
    program compiled beyond the online one (a held-scale call of 4 first, as a loop's call
    during a run; then the free-scale 8 in chunks hits the jit cache)."""
    from bamf_jax.backend import pgo

    truth, v, links, _, _ = _imu_gap_problem()
    rig = scene.make_rig(1)
    D = np.ones((12, 1, scene.H, scene.W), np.float32)
    imu = dict(links=links, v=v, bias=np.zeros((12, 6)), gravity=9.81)
    rel = _all_links(truth)
    start = truth.copy()
    start[1:, 4:] += 0.02 * np.arange(1, 12)[:, None]  # a drift to remove
    one = optimize(rig, start, D, rel, None, iters=8, imu=imu, free_scale=True)
    optimize(rig, start, D, rel, None, iters=4, imu=imu, gravity_information=1e3)  # the online call
    before = pgo._solve._cache_size()
    two = optimize(rig, start, D, rel, None, iters=8, imu=imu, free_scale=True, chunk_iters=4)
    assert pgo._solve._cache_size() == before, "the chunked final call compiled a program of its own"
    np.testing.assert_allclose(two["T_w_b"], one["T_w_b"], atol=1e-5)
    np.testing.assert_allclose(two["v"], one["v"], atol=1e-5)
    np.testing.assert_allclose(two["scale"], one["scale"], rtol=1e-6)
    np.testing.assert_allclose(two["scale_sigma"], one["scale_sigma"], rtol=1e-3)
    np.testing.assert_allclose(two["cost"], one["cost"], rtol=1e-4)
    assert two["cost"].shape == (9,) and two["status"] == one["status"] == 0
    assert two["scale_sigma"] > 0 and abs(two["scale"] - 1.0) < 1e-2


def test_final_scale_is_not_applied_where_the_imu_does_not_observe_it():
    """At constant velocity the IMU cannot tell the map's size (a larger map with faster
    velocities fits it as well): the scale's σ is far above the bound, so the backend keeps the
    frontend's scale and reruns the final optimisation as the online calls do."""
    from types import SimpleNamespace

    from bamf_jax.backend import Backend, BackendConfig
    from tests.backend import twin_scene as TS

    truth, v, links, _, _ = _imu_gap_problem(_constant_velocity)
    small = truth.copy()
    small[:, 4:] = truth[0, 4:] + (truth[:, 4:] - truth[0, 4:]) / 1.04
    bk = Backend(BackendConfig(retrieval=False), TS.build_rig(), 1, 8, 8, inertial=True)
    h, w = bk.store.h, bk.store.w
    for k in range(12):
        T_ij = host_se3.compose(host_se3.inverse(small[k]), small[k + 1]) if k < 11 else truth[0]
        bk.store.add({"key": k, "T_w_b": small[k], "v": v[k], "bias": np.zeros(6), "disps": np.ones((1, h, w)),
                      "conf": np.ones((1, h, w)), "images": np.zeros((bk.store.cams, bk.store.H, bk.store.W), np.uint8),
                      "gauge_scale": 1.0, "gauge_R": np.array([1.0, 0, 0, 0]), "gauge_t": np.zeros(3),
                      "rel_valid": np.array([k < 11]), "rel_key_j": np.array([k + 1]), "rel_T": T_ij[None],
                      "rel_cov": np.diag([1e-6] * 6)[None], "rel_m": np.array([1000]),
                      "pim": links[min(k, 10)][2], "pim_valid": k < 11, "pim_key_j": k + 1})
    state = SimpleNamespace(gauge_scale=1.0, gauge_R=np.array([1.0, 0, 0, 0]), gauge_t=np.zeros(3))
    bk.finish([], state)
    rej = bk.stats()["final_scale_rejected"]
    assert rej is not None and rej["sigma"] > 10 * bk.cfg.final_scale_max_sigma, rej
    assert bk.scale == 1.0 and len(bk.calls) == 1 and bk.calls[0]["scale_sigma"] == 0.0
    assert bk.calls[0]["imu_factors"] == 0  # "gaps": every link has its relative-pose factor
    np.testing.assert_allclose(bk.store.T_w_b[:, 4:], small[:, 4:], atol=1e-4)  # the frontend's shape and size


@pytest.mark.parametrize("final_scale", [False, True])
def test_final_scale_recovers_the_metric_scale_from_the_imu(final_scale):
    """The frontend's map 4% too small (positions and relative-pose translations in its units,
    the IMU metric, noise-free on a figure-eight): with ``final_scale`` the final optimisation
    finds the scale from the IMU factors alone and every keyframe, the window's included, lands
    on the truth, with depth maps divided by the same scale; without it the map stays small."""
    from types import SimpleNamespace

    from bamf_jax.backend import Backend, BackendConfig
    from tests.backend import twin_scene as TS

    truth, v, links, _, _ = _imu_gap_problem()
    s_true, p0 = 1.04, truth[0, 4:]
    small = truth.copy()
    small[:, 4:] = p0 + (truth[:, 4:] - p0) / s_true
    bk = Backend(BackendConfig(retrieval=False, final_scale=final_scale, final_scale_max_sigma=0.05), TS.build_rig(), 1, 8,
                 8, inertial=True)  # 3.5 s of a figure-eight: σ 0.009 (a 140 s Hilti run: 0.00013)
    h, w = bk.store.h, bk.store.w

    def record(k):
        T_ij = host_se3.compose(host_se3.inverse(small[k]), small[k + 1]) if k < 11 else truth[0]
        return {"key": k, "T_w_b": small[k], "v": v[k], "bias": np.zeros(6), "disps": np.full((1, h, w), 0.5),
                "conf": np.ones((1, h, w)), "images": np.zeros((bk.store.cams, bk.store.H, bk.store.W), np.uint8),
                "gauge_scale": 1.0, "gauge_R": np.array([1.0, 0, 0, 0]), "gauge_t": np.zeros(3),
                "rel_valid": np.array([k < 11]), "rel_key_j": np.array([k + 1]), "rel_T": T_ij[None],
                "rel_cov": np.diag([1e-6] * 6)[None], "rel_m": np.array([1000]),
                "pim": links[min(k, 10)][2], "pim_valid": k < 11, "pim_key_j": k + 1}

    for k in range(8):
        bk.store.add(record(k))
    state = SimpleNamespace(gauge_scale=1.0, gauge_R=np.array([1.0, 0, 0, 0]), gauge_t=np.zeros(3))
    bk.finish([record(k) for k in range(8, 12)], state)
    call = bk.calls[-1]
    err = np.linalg.norm(np.stack(list(bk.poses().values()))[:, 4:] - truth[:, 4:], axis=1)
    if final_scale:
        assert call["imu_factors"] == 7 and call["status"] == 0  # every link among the 8 stored
        np.testing.assert_allclose(bk.scale, s_true, rtol=2e-3)
        assert bk.stats()["final_scale"] == bk.scale and bk.stats()["final_scale_rejected"] is None
        assert 0 < call["scale_sigma"] <= bk.cfg.final_scale_max_sigma, call["scale_sigma"]
        assert err.max() < 0.01, err
        np.testing.assert_allclose(bk.store.disps, 0.5 / bk.scale, rtol=1e-6)
        f = bk.store.factors[3]  # the relative poses are metric now too
        np.testing.assert_allclose(f.T_ij[4:], host_se3.compose(host_se3.inverse(truth[3]), truth[4])[4:], atol=2e-3)
    else:
        assert bk.scale == 1.0 and err.max() > 0.05, err
        np.testing.assert_allclose(bk.store.disps, 0.5)


def test_free_scale_needs_imu_factors():
    rig = scene.make_rig(1)
    T = np.tile(np.array([1.0, 0, 0, 0, 0, 0, 0]), (3, 1))
    with pytest.raises(ValueError, match="free_scale"):
        optimize(rig, T, np.ones((3, 1, scene.H, scene.W), np.float32), [(0, 1, T[0], np.eye(6))], None, 2,
                 free_scale=True)
