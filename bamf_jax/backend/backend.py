"""The loop-closing backend: per retired keyframe, on the host, around jitted kernels.

``Backend.on_retired(record, state) -> state``: each keyframe that leaves the frontend's
window enters the store (``add_keyframe``), right after the frame that retired it (the run
loop's hook, ``backend.hook``); for it, two detectors in turn:

1. frame distance under the current estimates (the paper): up to ``max_candidates`` older
   keyframes, whose loop edges (DIS flow warm-started at the predicted reprojection, both
   directions, every depth camera) are verified;
2. if that found no loop, appearance retrieval (ORB bag of words, ``retrieval``): the
   best-scoring older keyframes get a relative pose from PnP on ORB matches, and the same dense
   edges and verification start from that pose instead of the current estimates, so loops are
   found after drift the estimates cannot see.

Verification, in order: the confident fraction, the refined median residual, and the χ² gate
against the pose graph (the covariance composed along the chain of odometry factors; in VIO a
link without a factor, a camera blackout, is bridged by the IMU's prediction). An accepted
loop, or every ``every`` keyframes, runs the semi-pose-graph BA (``pgo``; with the IMU factors
between stored keyframes in VIO); the frontend's window then moves rigidly with the correction
of the newest stored keyframe (``slam.gauge.apply_gauge``), so tracking continues in the
corrected world. ``finish`` runs the final global optimisation (the paper's last step) and adds
the keyframes still in the window, moved with it like the window during the run.

Rejected candidates are counted by reason (``stats["loops_rejected"]``; appearance ones
prefixed ``appearance/``), never used.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jaxlie
import jax.numpy as jnp
import numpy as np

from bamf_jax.backend import loops as L
from bamf_jax.backend.config import BackendConfig
from bamf_jax.backend.pgo import optimize
from bamf_jax.backend.store import KeyframeStore, RelFactor
from bamf_jax.flow.base import EdgeBatch, KeyframeImages
from bamf_jax.geometry import host_se3
from bamf_jax.slam import gauge as G
from bamf_jax.slam.kernels import reproject_edges


@dataclasses.dataclass
class Loop:
    key_a: int  # the older keyframe
    key_b: int  # the newer keyframe
    distance: float  # induced flow (grid px) at detection
    confident: float
    median_px: float
    d2: float
    T_ab: np.ndarray
    cov: np.ndarray
    sigma2: float
    edges: dict  # ii/jj as keys (not indices), ca, cb, target, weight
    detector: str = "frame_distance"  # or "appearance"
    score: float = float("nan")  # the normalised BoW score (appearance loops)


@jax.jit
def _apply_correction(state, R_wxyz, t):
    return G.apply_gauge(state, 1.0, jaxlie.SO3(R_wxyz), t)


def _yaw_only(R: np.ndarray) -> np.ndarray:
    yaw = np.arctan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Backend:
    def __init__(self, cfg: BackendConfig, rig, num_depth: int, stride: int, buffer: int, inertial: bool,
                 gravity: float = 9.81, provider: str = "classical", params: dict | None = None):
        """``rig``: the processing-size rig, depth cameras first (the frontend's ``prep.rig``);
        ``num_depth`` depth maps per keyframe at 1/``stride``; ``buffer`` the frontend's window
        (the default loop gap). ``provider`` and ``params``: the run's correspondence provider
        and its params; loop edges are measured with it (``flow.loop_flow``: the RFT network in
        an RFT run, DIS otherwise)."""
        from bamf_jax.flow import loop_flow

        self.cfg, self.inertial, self.gravity = cfg, inertial, gravity
        W, H = int(rig.width), int(rig.height)
        grid = rig.feature_grid(stride)
        self.rig = grid
        self.store = KeyframeStore(num_depth, int(grid.height), int(grid.width), rig.num_cameras, H, W)
        self.prep_rig, self.stride = rig, stride
        self.vocab = None
        if cfg.retrieval:
            from bamf_jax.backend import retrieval as RT

            self.vocab = RT.Vocabulary.load(cfg.vocabulary or RT.DEFAULT_VOCABULARY)
            self.rig_tables = RT.RigTables.of(rig)  # the lens masks are its validity (one unprojection)
            lens = self.rig_tables.valid
            self.orb_masks = RT.lens_patch_masks(lens, W)
        else:
            lens = rig.lens_masks()
        self.flow = loop_flow(provider, lens, stride, params)
        self.thresh = cfg.loop_thresh_at(W)
        self.min_gap = cfg.min_gap or buffer
        self.loops: list[Loop] = []
        self.rejected: dict[str, int] = {}
        self.candidates = 0
        # One row per verified candidate (``candidate_rows``): the keyframes, the detector, the
        # outcome, and the refined relative pose where the refinement got that far, so that a
        # benchmark can label each against the ground truth (loop precision and recall).
        self.candidate_log: list[dict] = []
        self._outcome: dict = {}
        self.imu_bridged = 0  # chain links the gate took from the IMU (no relative-pose factor)
        self.candidates_by = {"frame_distance": 0, "appearance": 0}
        self.gate_d2: list[float] = []
        self.calls: list[dict] = []
        self.timing = {"loop_search": 0.0, "retrieval": 0.0, "loop_edges": 0.0, "verification": 0.0,
                       "semi_pose_graph_ba": 0.0, "final_ba": 0.0}
        self._since_ba = 0
        self._pending_loops = 0
        self.peak_store_bytes = 0
        self.scale = 1.0  # the metric scale the final optimisation estimated (final_scale), else 1
        self.scale_rejected = None  # {scale, sigma} of a final scale estimate too uncertain to apply

    # ------------------------------------------------------------------ store
    def _world(self, state) -> tuple:
        s, R, t = jax.device_get((state.gauge_scale, state.gauge_R, state.gauge_t))
        return float(s), np.asarray(R, np.float64), np.asarray(t, np.float64)

    def on_retired(self, record: dict, state):
        """One keyframe that left the window (``slam.run``'s hook, right after the frame that
        retired it): store it, search and verify its loops, optimise when due; returns the
        (possibly corrected) frontend state, which the next frame starts from."""
        self.store.sync(self._world(state))
        self.add_keyframe(record)
        self.peak_store_bytes = max(self.peak_store_bytes, self.store.nbytes())
        due_loop = self._pending_loops > 0 and self._since_ba >= self.cfg.min_interval
        if due_loop or (self.cfg.every and self._since_ba >= self.cfg.every):
            state = self._optimize_and_move(state, "loop" if self._pending_loops else "periodic")
        return state

    def add_keyframe(self, r: dict) -> bool:
        """One retired-keyframe record (store world) into the store, then its loop search
        (frame distance, else appearance); True when a loop was accepted."""
        self.store.add(r, self._features(r))
        self._since_ba += 1
        found = self._search(len(self.store) - 1)
        self._pending_loops += int(found)
        return found

    def _features(self, r: dict):
        if self.vocab is None:
            return None
        from bamf_jax.backend import retrieval as RT

        t0 = time.perf_counter()
        f = RT.describe(np.asarray(r["images"], np.uint8), self.orb_masks, self.vocab)
        self.timing["retrieval"] += time.perf_counter() - t0
        return f

    # ------------------------------------------------------------------ loop search
    def _search(self, b: int) -> bool:
        found = self._search_distance(b)
        if not found and self.vocab is not None:
            found = self._search_appearance(b)
        return found

    def _near_accepted(self, a: int, b: int) -> bool:
        idx = self.store.index
        return any(abs(idx[lp.key_a] - a) <= self.cfg.nms and abs(idx[lp.key_b] - b) <= self.cfg.nms for lp in self.loops)

    def _search_appearance(self, b: int) -> bool:
        """DBoW2-style: scores of b's BoW vector against every keyframe older than the gap,
        normalised by its score with the previous keyframe; the best above the threshold are
        verified from a PnP pose. Keyframes the frame distance already saw as near are skipped
        (they were its candidates)."""
        from bamf_jax.backend import retrieval as RT

        st, cfg = self.store, self.cfg
        n_old = b - self.min_gap
        if n_old <= 0 or b < 1:
            return False
        t0 = time.perf_counter()
        F, V = st.features, st.bows
        ref = float(RT.scores(V[b], V[b - 1 : b])[0])
        s = RT.scores(V[b], V[:n_old])
        eta = s / max(ref, 1e-6)
        self.timing["retrieval"] += time.perf_counter() - t0
        tried = 0
        for a in (int(x) for x in np.argsort(-eta)):
            if tried >= cfg.retrieval_candidates or eta[a] < cfg.retrieval_min_score:
                break
            if a in self._distance_near or self._near_accepted(a, b):
                continue
            tried += 1
            self.candidates += 1
            self.candidates_by["appearance"] += 1
            t0 = time.perf_counter()
            pose = RT.relative_pose(self.rig_tables, self.stride, F[a], F[b], st.disps[a], st.conf[a],
                                    min_inliers=cfg.pnp_min_inliers)
            self.timing["retrieval"] += time.perf_counter() - t0
            if "T_ab" not in pose:
                self._log_candidate(a, b, "appearance", float(self._last_d[a]))
                self._reject("appearance/" + pose["reason"])
                continue
            self._log_candidate(a, b, "appearance", float(self._last_d[a]))
            if self._verify(a, b, float(self._last_d[a]), T_b=host_se3.compose(st.T_w_b[a], pose["T_ab"]), detector="appearance",
                            score=float(eta[a])):
                return True
        return False

    def _search_distance(self, b: int) -> bool:
        st, cfg = self.store, self.cfg
        t0 = time.perf_counter()
        n_old = b - self.min_gap
        self._distance_near = set()
        if n_old <= 0:
            return False
        d = L.frame_distances(self.rig, st.T_w_b[b], st.disps[b, 0], st.T_w_b[:n_old], st.disps[:n_old, 0], cfg.min_valid)
        self.timing["loop_search"] += time.perf_counter() - t0
        order = [int(a) for a in np.argsort(d) if d[a] < self.thresh]
        self._distance_near, self._last_d = set(order), d
        accepted = False
        tried = 0
        for a in order:
            if tried >= cfg.max_candidates:
                break
            if self._near_accepted(a, b):
                continue
            tried += 1
            self.candidates += 1
            self.candidates_by["frame_distance"] += 1
            self._log_candidate(a, b, "frame_distance", float(d[a]))
            ok = self._verify(a, b, float(d[a]))
            accepted |= ok
            if ok:
                break
        return accepted

    def _log_candidate(self, a: int, b: int, detector: str, distance: float) -> None:
        """A new row of ``candidate_log``; ``_reject``, the refinement and the acceptance fill it."""
        st = self.store
        self._outcome = {"key_a": int(st.keys[a]), "key_b": int(st.keys[b]), "detector": detector,
                         "distance_px": distance, "outcome": None, "T_ab": None, "median_residual_px": None,
                         "d2_uninflated": None, "d2_gate": None, "chain_length_m": None, "gate_error": None}
        self.candidate_log.append(self._outcome)

    def _reject(self, reason: str, detector: str = "frame_distance") -> bool:
        if detector != "frame_distance" and "/" not in reason:
            reason = f"{detector}/{reason}"
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self._outcome["outcome"] = reason
        return False

    def _verify(self, a: int, b: int, dist: float, T_b: np.ndarray | None = None, detector: str = "frame_distance",
                score: float = float("nan")) -> bool:
        """Loop edges and the three checks. ``T_b``: b's pose to start from (appearance loops:
        from PnP; default the current estimate). The gate always compares with the graph's
        current relative pose."""
        st, cfg = self.store, self.cfg
        C = st.C
        reject = functools.partial(self._reject, detector=detector)
        t0 = time.perf_counter()
        # Loop edges: every depth camera, both directions (slot 0 = a, slot 1 = b).
        ii = np.array([0] * C + [1] * C, np.int32)
        jj = 1 - ii
        ca = np.array(list(range(C)) * 2, np.int32)
        cb = ca.copy()
        T = np.stack([st.T_w_b[a], st.T_w_b[b] if T_b is None else T_b])
        disps = np.stack([st.disps[a], st.disps[b]])
        coords, valid = jax.device_get(reproject_edges(self.rig, jaxlie.SE3(jnp.asarray(T, jnp.float32)),
                                                       jnp.asarray(disps, jnp.float32), ii, jj, ca, cb))
        kfs = [KeyframeImages(st.keys[a], st.images[a], st.keys[a]), KeyframeImages(st.keys[b], st.images[b], st.keys[b])]
        # Warm start at the predicted reprojection; where it leaves the other lens, no offset.
        grid = np.asarray(self.rig.camera(0).pixel_grid())
        batch = EdgeBatch(src=tuple(kfs[i] for i in ii), dst=tuple(kfs[j] for j in jj), ca=ca, cb=cb,
                          coords=np.where(valid[..., None], coords, grid[None]), valid=valid)
        corr = self.flow.correspond(batch)
        self.flow.forget({st.keys[a], st.keys[b]})
        self.timing["loop_edges"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            w = corr.weight[..., 0]
            lens = self.flow.grid_valid[ca]
            confident = float(np.sum((w > 0.5) & lens) / max(np.sum(lens), 1))
            if confident < cfg.min_confident:
                return reject("few_confident")
            ref = L.refine_loop(self.rig, T[0], T[1], disps[0], disps[1], ii, jj, ca, cb, corr.target, corr.weight)
            if ref["status"] != 0 or not np.isfinite(ref["median_px"]):
                return reject("refinement_failed")
            self._outcome.update(T_ab=np.asarray(ref["T_ab"], np.float64).tolist(),
                                 median_residual_px=float(ref["median_px"]))
            if ref["median_px"] > cfg.max_residual_px:
                return reject("residual")
            T_ab_graph = host_se3.compose(host_se3.inverse(st.T_w_b[a]), st.T_w_b[b])
            chain = self._chain(a, b)
            if chain is None:
                return reject("no_graph_path")
            length = L.chain_length(chain)
            drift = None if self.inertial else L.drift_covariance(length, cfg.gate_drift_trans, cfg.gate_drift_rot)
            cov_graph = L.chain_covariance(chain)
            ok, d2, _ = L.gate(T_ab_graph, ref["T_ab"], cov_graph, ref["cov"], cfg.gate_cov_scale, cfg.gate_prob, drift)
            # the statistic with the covariances as the factors state them (no κ, no drift), for calibration
            d2_raw = L.gate(T_ab_graph, ref["T_ab"], cov_graph, ref["cov"], 1.0, cfg.gate_prob)[1]
            self.gate_d2.append(d2_raw)
            self._outcome.update(d2_uninflated=float(d2_raw), d2_gate=float(d2), chain_length_m=length,
                                 gate_error=host_se3.log(host_se3.compose(host_se3.inverse(T_ab_graph),
                                                                          ref["T_ab"])).tolist())
            if not ok:
                return reject("chi2_gate")
            keys = np.array([st.keys[a], st.keys[b]])
            self.loops.append(Loop(st.keys[a], st.keys[b], dist, confident, ref["median_px"], d2, ref["T_ab"], ref["cov"],
                                   ref["sigma2"], dict(ii=keys[ii], jj=keys[jj], ca=ca, cb=cb, target=corr.target,
                                                       weight=corr.weight), detector, score))
            self._outcome["outcome"] = "accepted"
            return True
        finally:
            self.timing["verification"] += time.perf_counter() - t0

    def _chain(self, a: int, b: int):
        """The odometry factors linking store entries a..b consecutively (in VIO a missing one
        is bridged by the IMU interval between the two keyframes), or None if a link is
        missing."""
        st = self.store
        by_pair = {(f.key_i, f.key_j): f for f in st.factors if f.kind == "odometry"}
        keys = st.keys
        out = []
        for k in range(a, b):
            f = by_pair.get((keys[k], keys[k + 1]))
            if f is not None:
                out.append((f.T_ij, f.cov))
                continue
            m = st.imu[k] if self.inertial else None
            if m is None or m[1] != keys[k + 1]:
                return None
            out.append(L.imu_relative_pose(st.T_w_b[k], st.v[k], m[0], self.gravity, *self.cfg.imu_bridge_sigmas))
            self.imu_bridged += 1
        return out

    # ------------------------------------------------------------------ optimisation
    def _problem(self):
        st, cfg = self.store, self.cfg
        idx = st.index
        c = cfg.factor_cov_scale  # σ̂²H⁻¹ of correlated dense-flow residuals, calibrated
        rel = [(idx[f.key_i], idx[f.key_j], f.T_ij, f.cov * c) for f in st.factors if f.key_i in idx and f.key_j in idx]
        # The newest loops as reprojection edges (bounded); older ones as relative poses.
        edges, n_edges = [], 0
        for lp in reversed(self.loops):
            e = len(lp.edges["ii"])
            if n_edges + e <= cfg.loop_edge_capacity and lp.key_a in idx and lp.key_b in idx:
                edges.append(lp)
                n_edges += e
            elif lp.key_a in idx and lp.key_b in idx:
                rel.append((idx[lp.key_a], idx[lp.key_b], lp.T_ab, lp.cov * c))
        if edges:
            loop_edges = {
                "ii": np.concatenate([[idx[int(k)] for k in lp.edges["ii"]] for lp in edges]).astype(np.int32),
                "jj": np.concatenate([[idx[int(k)] for k in lp.edges["jj"]] for lp in edges]).astype(np.int32),
                "ca": np.concatenate([lp.edges["ca"] for lp in edges]),
                "cb": np.concatenate([lp.edges["cb"] for lp in edges]),
                "target": np.concatenate([lp.edges["target"] for lp in edges]),
                "weight": np.concatenate([lp.edges["weight"] / (max(lp.sigma2, 1e-12) * c) for lp in edges]),
            }
        else:
            loop_edges = None
        return rel, loop_edges

    def _run_ba(self, iters: int, kind: str, allow_scale: bool = True) -> None:
        st = self.store
        t0 = time.perf_counter()
        rel, loop_edges = self._problem()
        # The final optimisation in VIO with ``final_scale``: every IMU link, velocities and
        # biases free, and the global scale free (see ``BackendConfig.final_scale``).
        free_scale = kind == "final" and self.inertial and self.cfg.final_scale and allow_scale
        mode = "all" if free_scale else self.cfg.imu_factors
        links = st.imu_links() if (self.inertial and mode != "none") else []
        if mode == "gaps":
            have = {(f.key_i, f.key_j) for f in st.factors if f.kind == "odometry"}
            links = [(i, j, p) for i, j, p in links if (st.keys[i], st.keys[j]) not in have]
        # "gaps": isolated factors, with the frontend's velocities and biases held (free, one
        # factor could take a gap's whole position error into the two velocities)
        imu = dict(links=links, v=st.v, bias=st.bias, gravity=self.gravity,
                   hold_motion=mode == "gaps") if links else None
        free_scale = free_scale and imu is not None
        # The roll/pitch prior holds the frontend's gravity direction; with an IMU factor on
        # every link the IMU observes it itself, and the prior would push its error into the scale
        # and biases (room1 30 s replay: scale 0.988 with the prior, 0.995 without; truth 1.000).
        prior = self.cfg.gravity_information if (self.inertial and not free_scale) else None
        res = optimize(self.rig, st.T_w_b, st.disps, rel, loop_edges, iters, prior,
                       linear_solver=self.cfg.linear_solver, imu=imu, free_scale=free_scale,
                       edge_capacity=self.cfg.loop_edge_capacity, chunk_iters=self.cfg.iters)
        dt = time.perf_counter() - t0
        ok = res["status"] == 0 and np.all(np.isfinite(res["T_w_b"])) and np.isfinite(res["scale"])
        if free_scale and not res["scale_sigma"] <= self.cfg.final_scale_max_sigma:
            # The IMU does not observe the scale here (e.g. constant velocity): keep the
            # frontend's and run the final optimisation as the online calls do.
            self.scale_rejected = {"scale": res["scale"], "sigma": res["scale_sigma"]}
            self.timing["final_ba"] += time.perf_counter() - t0
            return self._run_ba(iters, kind, allow_scale=False)
        if ok:
            st.set_poses(res["T_w_b"])
            st.disps[:] = res["disps"]
            if imu is not None:
                st.set_motion(res["v"], res["bias"])
        self.scale = res["scale"] if ok else 1.0
        self.calls.append({"kind": kind, "keyframes": len(st), "relative_pose_factors": len(rel),
                           "imu_factors": len(links), "scale": res["scale"], "scale_sigma": res["scale_sigma"],
                           "loop_edges": 0 if loop_edges is None else len(loop_edges["ii"]), "seconds": dt,
                           "cost_before": float(res["cost"][0]), "cost_after": float(res["cost"][-1]),
                           "status": res["status"]})
        self.timing["final_ba" if kind == "final" else "semi_pose_graph_ba"] += dt
        self._since_ba = 0
        self._pending_loops = 0

    def _correction(self, before: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R, t): the rigid correction that took the newest stored keyframe from ``before`` to
        its pose now (yaw only in VIO: roll and pitch are observed); the frontend's window, which
        is not in the store, moves with it."""
        after = self.store.T_w_b[-1]
        R = host_se3.quat_to_matrix(after[:4]) @ host_se3.quat_to_matrix(before[:4]).T
        if self.inertial:
            R = _yaw_only(R)
        return R, after[4:] - R @ before[4:]

    def _optimize_and_move(self, state, kind: str):
        before = self.store.T_w_b[-1].copy()
        self._run_ba(self.cfg.iters, kind)
        R, t = self._correction(before)
        state = _apply_correction(state, jnp.asarray(host_se3.matrix_to_quat(R), state.T_w_b.dtype),
                                  jnp.asarray(t, state.T_w_b.dtype))
        self.store.set_world(self._world(state))
        return state

    def finish(self, window_records: list[dict], state) -> None:
        """The final global optimisation over the stored keyframes; then the keyframes still in
        the window join the store, moved rigidly with the newest stored keyframe's correction,
        as after every backend call during the run. They are not variables of the final BA: their
        relative-pose factors are made when they leave the window, so in the store they would be
        linked to each other only through the IMU factors of the "gaps" (velocities held), and the
        BA let them drift: on a 30 s room1 capture (``benchmarks/bench_pgo_replay.py``) the last
        keyframe went from 1.7 to 6.1 cm off and the keyframe ATE from 1.35 to 1.88 cm; moved
        rigidly, 1.42 cm. They were just optimised by the frontend's local BA with every
        reprojection factor, the best estimate of their shape there is."""
        self.store.sync(self._world(state))
        m = len(self.store)
        self.scale = 1.0
        if m > 1:
            before = self.store.T_w_b[-1].copy()
            self._run_ba(self.cfg.final_iters, "final")
            R, t = self._correction(before)
        for r in window_records:
            self.store.add(r, self._features(r))
        if m > 1 and len(self.store) > m:
            self.store.move_entries(m, R, t)
        if self.scale != 1.0:  # the metric scale the IMU of the whole run gave (final_scale)
            self.store.rescale(self.scale, self.store.T_w_b[0, 4:].copy())
        self.peak_store_bytes = max(self.peak_store_bytes, self.store.nbytes())

    # ------------------------------------------------------------------ outputs
    def poses(self) -> dict[int, np.ndarray]:
        return {k: self.store.T_w_b[i].copy() for k, i in self.store.index.items()}

    def stats(self) -> dict:
        return {
            "keyframes_stored": len(self.store),
            "store_bytes_per_keyframe": self.store.bytes_per_keyframe(),
            "store_peak_mb": self.peak_store_bytes / 2**20,
            "loop_candidates": self.candidates,
            "frame_distance_threshold_px": float(self.thresh),
            "loop_candidates_by_detector": dict(self.candidates_by),
            "loops_accepted": len(self.loops),
            "gate_links_bridged_by_imu": self.imu_bridged,
            "loops_accepted_by_detector": {k: sum(lp.detector == k for lp in self.loops) for k in self.candidates_by},
            "loops_rejected": dict(self.rejected),
            "gate_d2_uninflated": None if not self.gate_d2 else {
                "n": len(self.gate_d2), "median": float(np.median(self.gate_d2)),
                "p90": float(np.percentile(self.gate_d2, 90)), "max": float(np.max(self.gate_d2))},
            "ba_calls": len(self.calls),
            "ba_calls_detail": self.calls[-20:],
            "timing_s": dict(self.timing),
            "final_scale": self.scale,
            "final_scale_rejected": self.scale_rejected,
            "loop_flow": self.flow.name,  # what measured the loop edges: rft (the network) or classical (DIS)
            "retrieval": None if self.vocab is None else {"vocabulary_words": self.vocab.size,
                                                          "vocabulary": self.vocab.source},
        }

    def candidate_rows(self) -> list[dict]:
        """Every verified loop candidate: ``key_a``, ``key_b``, ``detector``, ``distance_px``,
        ``outcome`` ("accepted" or the rejection reason, as in ``loops_rejected``), ``T_ab``
        (the refined relative pose, wxyz_xyz in the map's units; None if the refinement did not
        run or failed), ``median_residual_px``; where the gate ran (else None): ``d2_uninflated``
        (its statistic with the covariances as the factors state them: no ``gate_cov_scale``, no
        drift term), ``d2_gate`` (the statistic the gate tested), ``chain_length_m`` (the path
        length of the chain from a to b) and ``gate_error`` (the 6-vector e, [v, ω])."""
        return [dict(r) for r in self.candidate_log]

    def loop_rows(self) -> list[dict]:
        return [{"key_a": lp.key_a, "key_b": lp.key_b, "distance_px": lp.distance, "confident": lp.confident,
                 "median_residual_px": lp.median_px, "d2": lp.d2,
                 "correspondences": int(np.sum(lp.edges["weight"][..., 0] > 0.5)), "detector": lp.detector,
                 "score": lp.score}
                for lp in self.loops]


__all__ = ["Backend", "BackendConfig", "Loop", "RelFactor"]
