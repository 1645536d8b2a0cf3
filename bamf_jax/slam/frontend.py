"""The BAMF frontend: motion filter, keyframes, tracking, local BA, sliding window, IMU init.

Per incoming frame (BAMF-SLAM §System Overview, DROID frontend §e):

1. *Motion filter*: mean flow of camera 0 against the last keyframe (grid px); below
   ``filter_thresh`` the frame is not a keyframe and only its pose relative to the last
   keyframe is recorded (filled in at the end, ``Trajectory filler``).
2. *Keyframe insertion*: the new keyframe's state is predicted (IMU propagation once the IMU
   is initialised, else a constant-velocity model with, in VIO, the gyroscope's rotation), its
   depth maps start as the previous keyframe's confident depths warped to the predicted pose.
3. *Tracking* (window of 1): only the new keyframe's state and depth maps are free; the
   previous keyframes are fixed; ``track_iters`` Gauss-Newton iterations.
4. *Local BA* over the last ``window`` keyframes with ``fixed_priors`` older ones fixed;
   ``local_iters`` iterations; then *keyframe culling* (the middle one of the last three goes
   when its neighbours are closer than ``keyframe_thresh``).
5. Keyframes leaving the window get *relative pose factors* with covariances (the backend's
   input) and their map points are streamed out; their buffer slot is reused (ring buffer).
6. In VIO mode, after ``imu_init_keyframes`` keyframes the four-step IMU initialisation runs
   (vision-only poses → static gravity/bias if static → inertial-only optimisation → the VI
   BA from then on), and IMU factors join every BA.

Host vs device: the graph bookkeeping (which keyframes, which edges) is host-side Python and
numpy; every BA problem is padded to the static capacities (``window + fixed_priors``
keyframes, ``edge_capacity`` edges), so the jitted solver compiles once per mode.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections import defaultdict

import cv2
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np

from bamf_jax.ba import BAConfig, BAState, Factors, ImuFactors, ReprojFactors, relative_pose_factor, solve, status_names
from bamf_jax.config import SlamConfig
from bamf_jax.flow.base import CorrespondenceProvider, EdgeBatch, KeyframeImages
from bamf_jax.geometry import Rig
from bamf_jax.imu import ImuNoise, InitConfig, InitStatus, initialize_inertial, slice_intervals
from bamf_jax.io import ImuData
from bamf_jax.slam import kernels


@dataclasses.dataclass
class Keyframe:
    """Host record of a keyframe in the window (its heavy arrays live in the ring buffer)."""

    key: int  # frame index in the sequence (unique)
    ts_ns: int
    slot: int  # ring-buffer slot
    T_w_b: np.ndarray  # (7,) wxyz_xyz
    v: np.ndarray  # (3,)
    bias: np.ndarray  # (6,)
    pim: object | None = None  # Preintegrated from the previous keyframe (None for the first)


@dataclasses.dataclass
class RetiredKeyframe:
    key: int
    ts_ns: int
    T_w_b: np.ndarray


@dataclasses.dataclass
class RelativePoseFactor:
    """Backend input: T_ij (body j in body i) with its covariance (jaxlie order [v, ω])."""

    key_i: int
    key_j: int
    T_ij: np.ndarray
    cov: np.ndarray
    n_residuals: int


@dataclasses.dataclass
class FrameRecord:
    """Every frame, for the output trajectory: its pose relative to a reference keyframe."""

    index: int
    ts_ns: int
    ref_key: int
    T_ref_frame: np.ndarray  # (7,) wxyz_xyz
    is_keyframe: bool
    imu_predicted: bool = False  # T_ref_frame came from IMU propagation (else a motion model)
    imu_delta: np.ndarray | None = None  # (8,) preintegrated [ΔR wxyz, Δp, Δt] from the reference keyframe


class Timers:
    """Accumulated wall time per stage (the paper's runtime-table columns), exclusive: time in a
    nested stage (the provider's feature extraction inside tracking, say) counts only there."""

    COLUMNS = ("io", "feature_extraction", "keyframe_check", "preintegration", "tracking", "local_ba", "relative_pose")

    def __init__(self):
        self.total = defaultdict(float)
        self._stack: list[list[float]] = []  # [start, time spent in nested stages]

    @contextlib.contextmanager
    def time(self, name: str):
        frame = [time.perf_counter(), 0.0]
        self._stack.append(frame)
        try:
            yield
        finally:
            self._stack.pop()
            elapsed = time.perf_counter() - frame[0]
            self.total[name] += elapsed - frame[1]
            if self._stack:
                self._stack[-1][1] += elapsed


def _se3(x) -> jaxlie.SE3:
    return jaxlie.SE3(jnp.asarray(x, jnp.float32))


def _np_se3(T: jaxlie.SE3) -> np.ndarray:
    return np.asarray(T.wxyz_xyz, np.float64)


def _imu_delta(pim) -> np.ndarray | None:
    """What the trajectory filler needs of a preintegration: [ΔR wxyz, Δp, Δt] (8,), float64."""
    if pim is None:
        return None
    return np.concatenate([np.asarray(pim.dR.wxyz, np.float64), np.asarray(pim.dp, np.float64), [float(pim.dt)]])


def _interp_se3(Ta: np.ndarray, Tb: np.ndarray, alpha: float) -> np.ndarray:
    """Geodesic interpolation Ta · Exp(α Log(Ta⁻¹ Tb)) (DROID trajectory filler initial guess)."""
    A, B = jaxlie.SE3(jnp.asarray(Ta)), jaxlie.SE3(jnp.asarray(Tb))
    return _np_se3(A @ jaxlie.SE3.exp(alpha * (A.inverse() @ B).log()))


class Frontend:
    """Host orchestrator of the jitted kernels. ``rig`` is at the processing resolution, with
    the depth cameras first (``SlamConfig.depth_cameras`` already applied by the driver)."""

    def __init__(
        self,
        cfg: SlamConfig,
        rig: Rig,
        num_depth_cameras: int,
        provider: CorrespondenceProvider,
        imu_noise: ImuNoise | None,
        stereo_pairs: tuple[tuple[int, int], ...],
        cross_pairs: tuple[tuple[int, int], ...],
        map_sink=None,
    ):
        self.cfg = cfg
        self.rig = rig
        self.rig_grid = rig.feature_grid(cfg.stride)
        self.C = num_depth_cameras
        self.provider = provider
        self.noise = imu_noise
        self.stereo_pairs, self.cross_pairs = stereo_pairs, cross_pairs
        self.map_sink = map_sink
        self.h, self.w = self.rig_grid.height, self.rig_grid.width
        self.N = cfg.window + cfg.fixed_priors  # BA keyframe capacity (static)
        self.E = cfg.max_edges
        self.inertial = False  # becomes True after a successful IMU initialisation
        self.scale = 1.0
        self.gravity_w = np.array([0.0, 0.0, -cfg.gravity])
        # Ring buffer: images for the provider, depth maps and confidence maps per slot.
        B = cfg.buffer
        n_cam = rig.num_cameras
        W, H = cfg.image_size
        self.buf_images = np.zeros((B, n_cam, H, W), np.uint8)
        self.buf_disps = np.ones((B, self.C, self.h, self.w), np.float32)
        self.buf_conf = np.zeros((B, self.C, self.h, self.w), np.float32)
        # Gauss-Newton information of each inverse depth from the last BA that had it free:
        # once a keyframe's depth is held fixed (a prior of the window), its edges are weighted
        # by how well that depth was observed (``Factors.disp_info``), so the depth of a view
        # that never saw parallax (a side camera during a static start) does not bias the poses.
        self.buf_info = np.zeros((B, self.C, self.h, self.w), np.float32)
        self.free_slots = list(range(B))
        self.kfs: list[Keyframe] = []
        self.retired: list[RetiredKeyframe] = []
        self.relpose: list[RelativePoseFactor] = []
        self.frames: list[FrameRecord] = []
        self.imu = ImuData(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
        self.timers = Timers()
        self.events = defaultdict(int)
        self.messages: list[str] = []
        self.lost_streak = 0
        self.t_ref_ns: int | None = None
        self._pending_relpose: dict[int, RelativePoseFactor] = {}
        self._empty = None  # padding Preintegrated, built on first use (``_empty_pim``)
        self._ba = {
            False: BAConfig(iters=cfg.local_iters, inertial=False, weight_scale=(cfg.stride / cfg.pixel_sigma) ** 2,
                            huber_delta=cfg.huber_px, robust=cfg.robust),
            True: BAConfig(iters=cfg.local_iters, inertial=True, weight_scale=(cfg.stride / cfg.pixel_sigma) ** 2,
                           huber_delta=cfg.huber_px, robust=cfg.robust),
        }

    # ------------------------------------------------------------------------------------------
    # public entry
    # ------------------------------------------------------------------------------------------
    def add_imu(self, imu: ImuData) -> None:
        """Append IMU samples (sorted, after the ones already held)."""
        if len(imu.ts_ns) == 0:
            return
        if len(self.imu.ts_ns) and imu.ts_ns[0] <= self.imu.ts_ns[-1]:
            keep = imu.ts_ns > self.imu.ts_ns[-1]
            imu = ImuData(imu.ts_ns[keep], imu.gyro[keep], imu.accel[keep])
        self.imu = ImuData(
            np.concatenate([self.imu.ts_ns, imu.ts_ns]),
            np.concatenate([self.imu.gyro, imu.gyro]),
            np.concatenate([self.imu.accel, imu.accel]),
        )

    def add_frame(self, index: int, ts_ns: int, images: np.ndarray, force_keyframe: bool = False) -> bool:
        """Process one synchronized multi-camera frame (N_cam, H, W) uint8; True if it became a keyframe.

        ``force_keyframe``: the driver forces the sequence's last frame, so that no frame of the
        output trajectory is an uncorrected extrapolation."""
        if self.t_ref_ns is None:
            self.t_ref_ns = int(ts_ns)
        if not self.kfs:
            self._insert_keyframe(index, ts_ns, images, first=True)
            return True
        last = self.kfs[-1]
        with self.timers.time("keyframe_check"):
            flow = self._mean_flow(last, index, images)
        gap = (ts_ns - last.ts_ns) * 1e-9
        if flow < self.cfg.filter_thresh and gap < self.cfg.max_keyframe_gap_s and not force_keyframe:
            pim = self._imu_between(last.ts_ns, ts_ns)
            T, _ = self._predict(last, ts_ns, pim)
            T_ref_frame = _np_se3(_se3(last.T_w_b).inverse() @ _se3(T))
            self.frames.append(FrameRecord(index, int(ts_ns), last.key, T_ref_frame, False, self.inertial and pim is not None,
                                           _imu_delta(pim)))
            return False
        self._insert_keyframe(index, ts_ns, images, first=False)
        return True

    def finish(self) -> None:
        """Retire every keyframe still in the window (relative pose factors, map points)."""
        while self.kfs:
            self._retire(self.kfs[0], next_kf=self.kfs[1] if len(self.kfs) > 1 else None)
            self.kfs.pop(0)

    # ------------------------------------------------------------------------------------------
    # motion model and motion filter
    # ------------------------------------------------------------------------------------------
    def _imu_between(self, t0_ns: int, t1_ns: int):
        """Preintegrated IMU from t0 to t1 at the latest keyframe's bias, or None if not covered."""
        if self.noise is None or len(self.imu.ts_ns) < 2 or self.imu.ts_ns[0] > t0_ns or self.imu.ts_ns[-1] < t1_ns:
            return None
        lo = max(int(np.searchsorted(self.imu.ts_ns, t0_ns, "right")) - 1, 0)
        hi = int(np.searchsorted(self.imu.ts_ns, t1_ns, "left")) + 1
        ts, g, a = self.imu.ts_ns[lo:hi], self.imu.gyro[lo:hi], self.imu.accel[lo:hi]
        with self.timers.time("preintegration"):
            try:
                iv = slice_intervals(ts, g, a, np.array([t0_ns, t1_ns], np.int64), self.cfg.imu_capacity,
                                     t_ref_ns=self.t_ref_ns, on_bad_interval="raise")
            except ValueError as e:
                self.events["imu_interval_rejected"] += 1
                msg = f"IMU interval {t0_ns}..{t1_ns} ns not used: {e}"
                if len(self.messages) < 50 and msg not in self.messages:
                    self.messages.append(msg)
                return None
            bias = self.kfs[-1].bias if self.kfs else np.zeros(6)
            pim = kernels.preintegrate_intervals(
                jnp.asarray(iv.ts, jnp.float32), jnp.asarray(iv.gyro, jnp.float32), jnp.asarray(iv.accel, jnp.float32),
                jnp.asarray(iv.mask), jnp.asarray(iv.t0, jnp.float32), jnp.asarray(iv.t1, jnp.float32),
                jnp.asarray(bias[None], jnp.float32), self.noise,
            )
        return jax.tree.map(lambda x: x[0], pim)

    def _predict(self, last: Keyframe, ts_ns: int, pim):
        """Predicted (T_w_b (7,), v (3,)) at ``ts_ns``: IMU propagation once initialised, else a
        constant-velocity model on the last two keyframes (in VIO with the gyroscope's rotation).
        ``pim``: ``_imu_between(last.ts_ns, ts_ns)`` (None where the IMU does not cover it)."""
        if self.inertial:
            if pim is not None:
                T, v = kernels.imu_predict(pim, _se3(last.T_w_b), jnp.asarray(last.v, jnp.float32), jnp.asarray(last.bias, jnp.float32),
                                           jnp.asarray(self.gravity_w, jnp.float32), jnp.float32(self.scale))
                return _np_se3(T), np.asarray(v, np.float64)
        T = last.T_w_b.copy()
        if len(self.kfs) >= 2:
            # DROID's damped constant-velocity model (§e.3, motion_damping 0.5), extrapolating at
            # most one previous keyframe interval ahead.
            prev = self.kfs[-2]
            dt_prev = (last.ts_ns - prev.ts_ns) * 1e-9
            alpha = (ts_ns - last.ts_ns) * 1e-9 / max(dt_prev, 1e-6)
            T = _interp_se3(prev.T_w_b, last.T_w_b, 1.0 + 0.5 * min(alpha, 1.0))
        if self.cfg.mode == "vio":
            # Before the IMU is initialised the gyroscope alone already gives the rotation
            # (R_j = R_i ΔR_ij; body-relative, so valid in the vision frame too): fast turns
            # are predicted instead of extrapolated.
            if pim is not None:
                R = kernels.imu_rotate(pim, _se3(last.T_w_b), jnp.asarray(last.bias, jnp.float32))
                T = np.concatenate([np.asarray(R.wxyz, np.float64), T[4:]])
        return T, last.v.copy()

    def _mean_flow(self, last: Keyframe, index: int, images: np.ndarray) -> float:
        """Mean flow (grid px) of camera 0 between the last keyframe and this frame (the provider's estimate)."""
        return float(self.provider.mean_flow(KeyframeImages(last.key, self.buf_images[last.slot], last.key),
                                             KeyframeImages(index, images, index)))

    # ------------------------------------------------------------------------------------------
    # keyframes
    # ------------------------------------------------------------------------------------------
    def _alloc_slot(self) -> int:
        if not self.free_slots:
            raise RuntimeError("keyframe ring buffer exhausted (buffer < window + priors?)")
        return self.free_slots.pop(0)

    def _insert_keyframe(self, index: int, ts_ns: int, images: np.ndarray, first: bool) -> None:
        slot = self._alloc_slot()
        self.buf_images[slot] = images
        self.buf_conf[slot] = 0.0
        self.buf_info[slot] = 0.0
        identity = np.array([1.0, 0, 0, 0, 0, 0, 0])
        if first:
            self.buf_disps[slot] = 1.0
            self.kfs.append(Keyframe(index, int(ts_ns), slot, identity.copy(), np.zeros(3), np.zeros(6)))
            self.frames.append(FrameRecord(index, int(ts_ns), index, identity.copy(), True))
            if self.stereo_pairs:
                with self.timers.time("tracking"):
                    self._optimize(track=True)  # depth from the stereo edges; the pose fixes the gauge
            return
        last = self.kfs[-1]
        pim = self._imu_between(last.ts_ns, ts_ns)
        T, v = self._predict(last, ts_ns, pim)
        kf = Keyframe(index, int(ts_ns), slot, T, v, last.bias.copy(), pim)
        self.buf_disps[slot] = self._initial_disps(last, T)
        self.kfs.append(kf)
        # The prediction relative to the previous keyframe: the trajectory filler corrects the
        # non-keyframes in between by how far the optimised pose moved away from it.
        self.frames.append(FrameRecord(index, int(ts_ns), last.key, _np_se3(_se3(last.T_w_b).inverse() @ _se3(T)), True,
                                       self.inertial and pim is not None, _imu_delta(pim)))

        with self.timers.time("tracking"):
            stats = self._optimize(track=True)
        self._check_tracking(kf, stats)
        with self.timers.time("local_ba"):
            self._optimize(track=False)
        self._cull()
        if self.cfg.mode == "vio" and not self.inertial and len(self.kfs) >= self.cfg.imu_init_keyframes:
            self._initialize_imu()
        while len(self.kfs) > self.N:
            self._retire(self.kfs[0], self.kfs[1])
            self.kfs.pop(0)
        self._trim_imu()

    def _initial_disps(self, last: Keyframe, T_w_new: np.ndarray) -> np.ndarray:
        """Depth maps of a new keyframe: the previous keyframe's confident depths warped to the
        predicted pose (``kernels.warp_disps``), one-cell splatting gaps closed by a 3×3 max,
        the remaining cells at the median of what landed (of the previous map if too little
        did). A constant start (DROID: the mean of the last keyframes) leaves the depth of
        views without a stereo partner to converge over many BA rounds, and a keyframe that
        leaves the window before that turns its wrong depths into fixed priors."""
        src = self.buf_disps[last.slot]
        fallback = np.median(src.reshape(self.C, -1), axis=1)
        mask = self.buf_conf[last.slot] > 0.5
        warped = np.asarray(kernels.warp_disps(self.rig_grid, _se3(last.T_w_b), _se3(T_w_new), jnp.asarray(src),
                                               jnp.asarray(mask)))
        out = np.empty_like(src)
        for c in range(self.C):
            m = warped[c]
            m = np.where(m > 0, m, cv2.dilate(m, np.ones((3, 3), np.uint8)))
            landed = m > 0
            fill = np.median(m[landed]) if landed.mean() > 0.1 else fallback[c]
            out[c] = np.where(landed, m, fill)
        return out

    def _check_tracking(self, kf: Keyframe, stats) -> None:
        conf = self.buf_conf[kf.slot]
        frac = float(np.mean(conf > 0.5)) if conf.size else 0.0
        if stats is None or frac < self.cfg.min_confident or int(stats.status) != 0:
            self.events["tracking_weak"] += 1
            self.lost_streak += 1
            if stats is not None and int(stats.status) != 0 and len(self.messages) < 50:
                self.messages.append(f"keyframe {kf.key}: BA status {status_names(int(stats.status))}")
            if self.lost_streak >= 3 and not self.inertial:
                # Documented re-initialisation (VO): keep the predicted pose, restart the depth
                # of the newest keyframe from its stereo/cross edges and continue.
                self.events["reinitialized"] += 1
                self.buf_disps[kf.slot] = 1.0
                self.lost_streak = 0
        else:
            self.lost_streak = 0

    def _cull(self) -> None:
        """Remove the middle of the last three keyframes when its neighbours are close (DROID §e.3)."""
        if len(self.kfs) < 4:  # never the anchor
            return
        a, m, b = self.kfs[-3], self.kfs[-2], self.kfs[-1]
        d = self._frame_distance(a, b)
        if d >= self.cfg.keyframe_thresh or (b.ts_ns - a.ts_ns) * 1e-9 > self.cfg.max_keyframe_gap_s:
            return
        # m becomes an ordinary frame at its optimised pose relative to a; whatever referred to m
        # (the frames after it, b's prediction record) now refers to a. b's IMU interval starts at a.
        T_a_m = _se3(a.T_w_b).inverse() @ _se3(m.T_w_b)
        for fr in self.frames:
            if fr.index == m.key:
                fr.ref_key, fr.T_ref_frame, fr.is_keyframe = a.key, _np_se3(T_a_m), False
            elif fr.ref_key == m.key:
                fr.ref_key, fr.T_ref_frame = a.key, _np_se3(T_a_m @ _se3(fr.T_ref_frame))
            else:
                continue
            if fr.imu_delta is not None:  # the IMU delta now starts at a
                fr.imu_delta = _imu_delta(self._imu_between(a.ts_ns, fr.ts_ns))
        b.pim = self._imu_between(a.ts_ns, b.ts_ns) if b.pim is not None else None
        self.provider.forget({m.key})
        self.free_slots.append(m.slot)
        self.kfs.remove(m)
        self.events["keyframes_culled"] += 1

    def _frame_distance(self, a: Keyframe, b: Keyframe) -> float:
        """Mean induced flow (grid px) of depth camera 0 between two keyframes, both directions
        averaged (DROID ``depth_video.distance``, bidirectional, β = 1: full flow only).

        Evaluated with the BA problem's padded shapes, so it reuses the compiled reprojection."""
        N, E = self.N, self.E
        T = np.tile([1.0, 0, 0, 0, 0, 0, 0], (N, 1))
        T[0], T[1] = a.T_w_b, b.T_w_b
        disps = np.ones((N, self.C, self.h, self.w), np.float32)
        disps[0], disps[1] = self.buf_disps[a.slot], self.buf_disps[b.slot]
        ii, jj = np.zeros(E, np.int32), np.zeros(E, np.int32)
        ii[0], jj[0], ii[1], jj[1] = 0, 1, 1, 0
        z = np.zeros(E, np.int32)
        coords, valid = kernels.reproject_edges(self.rig_grid, _se3(T), jnp.asarray(disps), ii, jj, z, z)
        grid = np.asarray(self.rig_grid.camera(0).pixel_grid())
        flow = np.linalg.norm(np.asarray(coords[:2]) - grid[None], axis=-1)
        ok = np.asarray(valid[:2])
        per = [flow[e][ok[e]].mean() if ok[e].any() else 1e3 for e in range(2)]
        return 0.5 * (per[0] + per[1])

    # ------------------------------------------------------------------------------------------
    # BA problems
    # ------------------------------------------------------------------------------------------
    def _edges(self, n: int, free: np.ndarray, disp_free: np.ndarray, track: bool) -> list[tuple[int, int, int, int]]:
        """(i, j, ca, cb) in window positions, both directions; only edges touching a free variable.

        Order is priority (the capacity cuts the tail): stereo edges of keyframes with free
        depth, then temporal edges by increasing keyframe distance, oldest pairs first. (Newest
        first, so that the capacity drops the pairs next to the fixed priors, measured worse:
        Hilti 4-camera 40 s 2.5 → 4.0 cm; the window loses its anchor to the priors.)"""
        edges = []
        new = n - 1
        for i in range(n):
            if disp_free[i]:
                edges += [(i, i, a, b) for a, b in self.stereo_pairs]
        for dist in range(1, self.cfg.radius + 1):
            for i in range(n - dist):
                j = i + dist
                if track and new not in (i, j):
                    continue
                if not (free[i] or free[j] or disp_free[i] or disp_free[j]):
                    continue
                for a in range(self.C):
                    edges += [(i, j, a, a), (j, i, a, a)]
                for a, b in self.cross_pairs:
                    edges += [(i, j, a, b), (j, i, a, b)]
        if len(edges) > self.E:
            self.events["edges_dropped"] += len(edges) - self.E
            edges = edges[: self.E]
        return edges

    def _window(self, track: bool):
        """Window keyframes and which of them have a free pose / free depth maps.

        Tracking frees only the newest keyframe; local BA the last ``window`` ones, with the
        older ones as fixed priors. While the sequence's first keyframe is in the window (and in
        VIO before the IMU is initialised) its pose stays fixed (the gauge) but its depth maps
        stay free."""
        kfs = self.kfs[-self.N:]
        n = len(kfs)
        free = np.zeros(n, bool)
        if track:
            free[-1] = True
        else:
            free[max(n - self.cfg.window, 0):] = True
        disp_free = free.copy()
        if kfs[0] is self.kfs[0] and not self.retired:
            disp_free[0] = not track or n == 1
            free[0] = False
        return kfs, free, disp_free

    def _optimize(self, track: bool):
        """One tracking or local-BA problem over the window; writes the result back."""
        kfs, free, disp_free = self._window(track)
        n = len(kfs)
        edges = self._edges(n, free, disp_free, track)
        if not edges:
            return None
        N, E, C, h, w = self.N, self.E, self.C, self.h, self.w
        pad = N - n
        T = np.concatenate([np.stack([k.T_w_b for k in kfs]), np.tile([1.0, 0, 0, 0, 0, 0, 0], (pad, 1))])
        v = np.concatenate([np.stack([k.v for k in kfs]), np.zeros((pad, 3))])
        bias = np.concatenate([np.stack([k.bias for k in kfs]), np.zeros((pad, 6))])
        disps = np.concatenate([self.buf_disps[[k.slot for k in kfs]], np.ones((pad, C, h, w), np.float32)])
        disp_info = jnp.asarray(np.concatenate([self.buf_info[[k.slot for k in kfs]], np.zeros((pad, C, h, w), np.float32)]))
        pose_fixed = np.concatenate([~free, np.ones(pad, bool)])
        disp_fixed = np.concatenate([~disp_free, np.ones(pad, bool)])
        motion_fixed = pose_fixed.copy() if self.inertial else np.ones(N, bool)
        if self.inertial and kfs[0] is self.kfs[0] and not self.retired and not track:
            motion_fixed[0] = False  # the anchor's velocity and biases are still unknown
        state = BAState.create(
            _se3(T), jnp.asarray(disps), v=jnp.asarray(v, jnp.float32), bias=jnp.asarray(bias, jnp.float32),
            scale=float(self.scale), pose_fixed=jnp.asarray(pose_fixed), motion_fixed=jnp.asarray(motion_fixed),
            # The scale (IMU factors only) is observable in local BA when cross-camera edges fix
            # the visual scale; without them it is a gauge direction and stays fixed.
            disp_fixed=jnp.asarray(disp_fixed),
            scale_fixed=not (self.inertial and not track and bool(self.stereo_pairs or self.cross_pairs)),
        )
        ii, jj, ca, cb = (np.array([e[k] for e in edges] + [0] * (E - len(edges)), np.int32) for k in range(4))
        valid = np.arange(E) < len(edges)
        reproj = None
        # VIO uses the inertial solver from the first keyframe (one compiled solver): before
        # the IMU is initialised its factors are all invalid and velocities/biases fixed.
        imu = self._imu_factors(kfs) if self.cfg.mode == "vio" else None
        sol = None
        iters = self.cfg.track_iters if track else self.cfg.local_iters
        calls = max(1, iters // self.cfg.local_iters) * self.cfg.rounds
        for _ in range(calls):
            coords, cvalid = kernels.reproject_edges(self.rig_grid, state.T_w_b, state.disps, ii, jj, ca, cb)
            corr = self._correspond(kfs, edges, np.asarray(coords)[: len(edges)], np.asarray(cvalid)[: len(edges)])
            target = np.zeros((E, h, w, 2), np.float32)
            weight = np.zeros((E, h, w, 2), np.float32)
            target[: len(edges)], weight[: len(edges)] = corr.target, corr.weight
            reproj = ReprojFactors.create(ii, jj, ca, cb, jnp.asarray(target), jnp.asarray(weight), jnp.asarray(valid))
            eta = None
            if corr.eta is not None:
                eta = np.zeros((N, C, h, w), np.float32)
                for e, (i, _, a, _) in enumerate(edges):
                    eta[i, a] = corr.eta[e]
                eta = jnp.asarray(eta)
            state, sol = solve(self.rig_grid, state, Factors(reproj=reproj, imu=imu, eta=eta, disp_info=disp_info),
                               self._ba[self.cfg.mode == "vio"])
        # Confidence of each free depth map: the best weight of the edges leaving it.
        w0 = np.asarray(reproj.weight[..., 0])
        info = np.asarray(sol.disp_information)
        for k in np.flatnonzero(disp_free):
            self.buf_conf[kfs[k].slot] = 0.0
            self.buf_info[kfs[k].slot] = info[k]
        for e, (i, _, a, _) in enumerate(edges):
            if disp_free[i]:
                s = kfs[i].slot
                self.buf_conf[s, a] = np.maximum(self.buf_conf[s, a], w0[e])
        self._write_back(kfs, state, n)
        if self.inertial:
            self.scale = float(state.scale)
        if not track:
            self._stash_relative_pose(kfs, free, state, reproj)
        return sol

    def _stash_relative_pose(self, kfs, free, state, reproj) -> None:
        """The relative pose factor of the oldest free keyframe to its successor, from this
        problem's edges with depths held fixed (BAMF §Semi-Pose-Graph BA). Recomputed at every
        local BA until the keyframe leaves the window; used when it retires."""
        p = int(np.argmax(free)) if free.any() else -1
        if p < 0 or p + 1 >= len(kfs):
            return
        with self.timers.time("relative_pose"):
            T_ij, cov, m = _relpose_jit(self.rig_grid, state, reproj, p, p + 1, self._ba[False].weight_scale)
        self._pending_relpose[kfs[p].key] = RelativePoseFactor(kfs[p].key, kfs[p + 1].key, _np_se3(T_ij), np.asarray(cov), int(m))

    def _correspond(self, kfs, edges, coords, valid):
        imgs = [KeyframeImages(k.key, self.buf_images[k.slot], k.key) for k in kfs]
        batch = EdgeBatch(
            src=tuple(imgs[e[0]] for e in edges), dst=tuple(imgs[e[1]] for e in edges),
            ca=np.array([e[2] for e in edges]), cb=np.array([e[3] for e in edges]), coords=coords, valid=valid,
        )
        with self.timers.time("feature_extraction"):
            return self.provider.correspond(batch)

    def _imu_factors(self, kfs) -> ImuFactors:
        """IMU factors between consecutive window keyframes, padded to ``N - 1`` (invalid where
        an interval has no preintegration, and everywhere before the IMU is initialised)."""
        K = self.N - 1
        i = np.arange(K, dtype=np.int32)
        valid = np.zeros(K, bool)
        pims = []
        for k in range(K):
            pim = kfs[k + 1].pim if k + 1 < len(kfs) else None
            if pim is not None and self.inertial:
                valid[k] = True
                pims.append(pim)
            else:
                pims.append(self._empty_pim())
        pim = jax.tree.map(lambda *x: jnp.stack(x), *pims)
        return ImuFactors.create(i, i + 1, pim, valid, gravity_w=tuple(self.gravity_w))

    def _empty_pim(self):
        """A padding ``Preintegrated`` (no samples integrated) with the shapes of a real one."""
        if self._empty is None:
            M = self.cfg.imu_capacity
            z = jnp.zeros((1, M), jnp.float32)
            pim = kernels.preintegrate_intervals(z, jnp.zeros((1, M, 3)), jnp.zeros((1, M, 3)), jnp.zeros((1, M), bool),
                                                 jnp.zeros(1), jnp.zeros(1), jnp.zeros((1, 6)), self.noise)
            self._empty = jax.tree.map(lambda x: x[0], pim)
        return self._empty

    def _write_back(self, kfs, state: BAState, n: int) -> None:
        T = np.asarray(state.T_w_b.wxyz_xyz, np.float64)
        v, bias, disps = np.asarray(state.v), np.asarray(state.bias), np.asarray(state.disps)
        for k in range(n):
            kfs[k].T_w_b, kfs[k].v, kfs[k].bias = T[k], v[k].astype(np.float64), bias[k].astype(np.float64)
            self.buf_disps[kfs[k].slot] = disps[k]

    # ------------------------------------------------------------------------------------------
    # retirement: relative pose factors, map points, ring-buffer slot
    # ------------------------------------------------------------------------------------------
    def _retire(self, kf: Keyframe, next_kf: Keyframe | None) -> None:
        f = self._pending_relpose.pop(kf.key, None)
        if f is not None and next_kf is not None and f.key_j == next_kf.key:
            self.relpose.append(f)
        if self.map_sink is not None:
            self.map_sink(self.rig, kf.T_w_b, self.buf_disps[kf.slot], self.buf_conf[kf.slot], self.buf_images[kf.slot])
        self.retired.append(RetiredKeyframe(kf.key, kf.ts_ns, kf.T_w_b.copy()))
        self.provider.forget({kf.key})
        self.free_slots.append(kf.slot)

    # ------------------------------------------------------------------------------------------
    # IMU initialisation (BAMF §IMU Initialization)
    # ------------------------------------------------------------------------------------------
    def _initialize_imu(self) -> None:
        kfs = self.kfs[-self.cfg.imu_init_keyframes:]
        stamps = np.array([k.ts_ns for k in kfs], np.int64)
        if self.imu.ts_ns.size < 2 or self.imu.ts_ns[0] > stamps[0] or self.imu.ts_ns[-1] < stamps[-1]:
            self.events["imu_init_no_data"] += 1
            return
        with self.timers.time("preintegration"):
            iv = slice_intervals(self.imu.ts_ns, self.imu.gyro, self.imu.accel, stamps, self.cfg.imu_capacity,
                                 t_ref_ns=self.t_ref_ns)
        T_v_b = _se3(np.stack([k.T_w_b for k in kfs]))
        # A rig with cross-camera edges is metric already: hold the scale at 1 (then a static
        # start initialises from the accelerometer alone instead of waiting for motion).
        known_scale = bool(self.stereo_pairs or self.cross_pairs)
        res = _init_jit(T_v_b, jax.tree.map(jnp.asarray, iv), self.noise,
                        config=InitConfig(gravity=self.cfg.gravity, known_scale=known_scale))
        status = InitStatus(int(res.status))
        s = float(res.scale)
        bias = np.asarray(res.bias, np.float64)
        implausible = self._implausible_init(s, bias)
        if status == InitStatus.OK and implausible:
            self.events["imu_init_implausible"] += 1
            self.messages.append(f"IMU initialisation after keyframe {kfs[-1].key} rejected: {implausible}")
            return
        self.events[f"imu_init_{status.name.lower()}"] += 1
        if status != InitStatus.OK:
            self.messages.append(f"IMU initialisation after keyframe {kfs[-1].key}: {status.name}; retrying at the next keyframe")
            return
        R_w_g = res.R_w_g

        def to_world(T):
            Tv = _se3(T)
            R = R_w_g @ Tv.rotation()
            p = s * (R_w_g @ Tv.translation())
            return _np_se3(jaxlie.SE3.from_rotation_and_translation(R, p))

        vel = np.asarray(res.velocities, np.float64)
        first = len(self.kfs) - len(kfs)
        for k, kf in enumerate(self.kfs):
            kf.T_w_b = to_world(kf.T_w_b)
            kf.v = vel[k - first] if k >= first else np.asarray(R_w_g.as_matrix()) @ kf.v * s
            kf.bias = bias.copy()
            self.buf_disps[kf.slot] /= s
        for r in self.retired:
            r.T_w_b = to_world(r.T_w_b)
        for fr in self.frames:  # relative poses: rotation unchanged, translation scaled
            T = fr.T_ref_frame.copy()
            T[4:] *= s
            fr.T_ref_frame = T
        for f in self.relpose:
            f.T_ij = f.T_ij.copy()
            f.T_ij[4:] *= s
        # Re-preintegrate every window interval at the estimated bias.
        for k in range(1, len(self.kfs)):
            self.kfs[k].pim = self._imu_between(self.kfs[k - 1].ts_ns, self.kfs[k].ts_ns)
        self.scale = 1.0
        self.inertial = True
        self.init_result = {"scale": s, "gravity_rotation_wxyz": np.asarray(R_w_g.wxyz).tolist(), "bias": bias.tolist(),
                            "keyframe": int(kfs[-1].key), "static_start": bool(res.static_start)}
        with self.timers.time("local_ba"):
            self._optimize(track=False)

    def _implausible_init(self, scale: float, bias: np.ndarray) -> str:
        """Why an initialisation that the optimiser accepted is still not believable ('' if it is).

        Consumer IMUs have accelerometer biases of a few 0.1 m/s² and gyroscope biases of a few
        0.01 rad/s (TUM-VI's BMI160, Hilti's BMI085); a rig with cross-camera edges already has
        metric scale, so the inertial scale must stay near 1. Beyond these, the vision poses and
        the IMU disagree (a tracking error, wrong time offset) and using the result would
        corrupt every later keyframe: the initialisation is retried instead."""
        why = []
        if np.linalg.norm(bias[:3]) > self.cfg.max_init_accel_bias:
            why.append(f"|b_a| = {np.linalg.norm(bias[:3]):.2f} m/s² > {self.cfg.max_init_accel_bias}")
        if np.linalg.norm(bias[3:]) > self.cfg.max_init_gyro_bias:
            why.append(f"|b_g| = {np.linalg.norm(bias[3:]):.3f} rad/s > {self.cfg.max_init_gyro_bias}")
        if (self.stereo_pairs or self.cross_pairs) and abs(np.log(max(scale, 1e-9))) > np.log(1.0 + self.cfg.max_init_scale_change):
            why.append(f"scale {scale:.3f} differs from the stereo scale by more than {self.cfg.max_init_scale_change:.0%}")
        return "; ".join(why)

    def _trim_imu(self) -> None:
        """Drop IMU samples older than the oldest keyframe held (the ring buffer of the IMU)."""
        if self.kfs and len(self.imu.ts_ns):
            keep = max(int(np.searchsorted(self.imu.ts_ns, self.kfs[0].ts_ns, "right")) - 2, 0)
            if keep > 0:
                self.imu = ImuData(self.imu.ts_ns[keep:], self.imu.gyro[keep:], self.imu.accel[keep:])

    # ------------------------------------------------------------------------------------------
    # outputs
    # ------------------------------------------------------------------------------------------
    def keyframe_poses(self) -> dict[int, np.ndarray]:
        poses = {r.key: r.T_w_b for r in self.retired}
        poses.update({k.key: k.T_w_b for k in self.kfs})
        return poses

    def keyframe_stamps(self) -> dict[int, int]:
        st = {r.key: r.ts_ns for r in self.retired}
        st.update({k.key: k.ts_ns for k in self.kfs})
        return st


_init_jit = jax.jit(initialize_inertial, static_argnames=("config",))
_relpose_jit = jax.jit(relative_pose_factor, static_argnames=("weight_scale",))
