"""Drivers of the functional core: a sequence through ``step``, chunk by chunk, and the outputs.

``run(seq, cfg)`` reads images and IMU on the host, stacks ``chunk`` frames into a ``FrameIn``
batch, puts it on the device explicitly and runs the jitted ``scan_frames`` (one program per
model, compiled on the first chunk; the last chunk is padded with invalid frames, so it
reuses the program). The host then turns the ``FrameOut`` records into the trajectory (every
frame, with the trajectory filler), the keyframes, the relative-pose factors and the map,
moving each record from the gauge it was emitted in into the final world
(``gauge.relative_correction``).

``run_batch(seqs, cfg)`` runs sequences of one rig and image size at once: the state and the
frames get a leading batch axis, ``jax.vmap`` maps ``scan_frames`` over it, and with several
local devices the batch axis is sharded over a 1-D mesh (``jax.sharding``). Shorter sequences
are padded with invalid frames. Under ``vmap`` every ``lax.cond`` of the step evaluates both
branches (XLA select), so a batched frame costs a keyframe's work: the throughput ratio
against sequential runs is measured in ``benchmarks/bench_core.py``.
"""

from __future__ import annotations

import dataclasses
import resource
import sys
import time
from pathlib import Path
from typing import Callable

import cv2
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np

from bamf_jax.config import SlamConfig
from bamf_jax.flow import host_call
from bamf_jax.io import Sequence, Trajectory
from bamf_jax.slam import gauge
from bamf_jax.geometry import Rig
from bamf_jax.imu import ImuNoise
from bamf_jax.slam.model import SlamModel, build_model
from bamf_jax.slam.state import EV, EVENTS, FrameIn, stamps_from_ns
from bamf_jax.slam.pipeline import init_state, scan_frames

_scan = jax.jit(scan_frames)


@dataclasses.dataclass(frozen=True)
class Prepared:
    cfg: SlamConfig
    rig: Rig  # processing resolution, depth cameras first
    order: tuple[int, ...]  # calibration camera index of each rig camera
    num_depth: int
    stereo_pairs: tuple[tuple[int, int], ...]
    cross_pairs: tuple[tuple[int, int], ...]
    noise: ImuNoise | None


def prepare(seq: Sequence, cfg: SlamConfig) -> Prepared:
    """Validate the configuration against the sequence and build the processing rig."""
    calib = seq.calibration
    cfg = cfg.for_rig(calib.rig, calib.source or seq.name)  # cameras by role -> indices of this calibration
    n_cal = calib.rig.num_cameras
    cams = tuple(range(n_cal)) if cfg.cameras is None else tuple(cfg.cameras)
    for c in cams:
        if not 0 <= c < n_cal:
            raise ValueError(f"SlamConfig.cameras={cfg.cameras}: camera {c} is not in the calibration "
                             f"({calib.source or seq.name}: {n_cal} cameras)")
    for c in cfg.depth_cameras + tuple(x for p in cfg.stereo_pairs + cfg.cross_pairs for x in p):
        if not 0 <= c < len(cams):
            raise ValueError(f"SlamConfig: camera index {c} (depth_cameras/stereo_pairs/cross_pairs) is outside the "
                             f"{len(cams)} selected cameras {cams}")
    pos = list(cfg.depth_cameras) + [k for k in range(len(cams)) if k not in cfg.depth_cameras]
    remap = {k: i for i, k in enumerate(pos)}  # selected index -> rig index
    order = tuple(cams[k] for k in pos)
    W, H = cfg.image_size
    rig = calib.rig.subset(order).resized(W, H)
    noise = None
    if calib.imu is not None:
        i = calib.imu
        noise = ImuNoise(i.gyro_noise_density, i.accel_noise_density, i.gyro_random_walk, i.accel_random_walk)
    if cfg.mode == "vio":
        if noise is None:
            raise ValueError(f"--mode vio needs an IMU calibration, and {calib.source or seq.name} has none "
                             "(pass an imu.yaml, or use --mode vo)")
        if len(seq.imu.ts_ns) < 2:
            raise ValueError(f"--mode vio: sequence {seq.name} has no IMU samples")
    return Prepared(
        cfg=cfg, rig=rig, order=order, num_depth=len(cfg.depth_cameras),
        stereo_pairs=tuple((remap[a], remap[b]) for a, b in cfg.stereo_pairs),
        cross_pairs=tuple((remap[a], remap[b]) for a, b in cfg.cross_pairs), noise=noise,
    )


def lens_masks(rig: Rig) -> np.ndarray:
    """(N_cam, H, W) bool: pixels where each camera's model is valid (inside the lens area)."""
    out = []
    for k in range(rig.num_cameras):
        cam = rig.camera(k)
        out.append(np.asarray(cam.unproject(cam.pixel_grid())[1]))
    return np.stack(out)


def pose_at(traj: Trajectory, ts_ns: int) -> np.ndarray:
    """``T_w_b`` (wxyz_xyz) of ``traj`` at ``ts_ns``: exact stamp if present, else geodesic interpolation."""
    k = int(np.searchsorted(traj.ts_ns, ts_ns))
    if k < len(traj.ts_ns) and traj.ts_ns[k] == ts_ns:
        return traj.wxyz_xyz[k]
    if k == 0 or k >= len(traj.ts_ns):
        raise ValueError(f"ground truth does not cover t = {ts_ns} ns ({traj.ts_ns[0]}..{traj.ts_ns[-1]})")
    a, b = traj.wxyz_xyz[k - 1], traj.wxyz_xyz[k]
    alpha = (ts_ns - traj.ts_ns[k - 1]) / (traj.ts_ns[k] - traj.ts_ns[k - 1])
    A, B = jaxlie.SE3(jnp.asarray(a)), jaxlie.SE3(jnp.asarray(b))
    return np.asarray((A @ jaxlie.SE3.exp(alpha * (A.inverse() @ B).log())).wxyz_xyz, np.float64)


class MapAccumulator:
    """Coloured points of confident depth-map pixels of retired keyframes (grid resolution).

    The grid bearings are computed once per rig: evaluating the camera model eagerly at every
    retirement recompiled its Newton loop each time (``fori_loop`` over a fresh closure), and
    those executables were never freed (measured: +7 MB per keyframe, 1.2 → 3.5 GB from 30 s to
    120 s)."""

    def __init__(self, min_conf: float = 0.5, stride: int = 8):
        self.min_conf, self.stride = min_conf, stride
        self.points: list[np.ndarray] = []
        self.colors: list[np.ndarray] = []
        self._rays = None  # per camera: (bearings (h, w, 3), valid (h, w), T_b_c (4, 4))

    def _rig_rays(self, rig: Rig):
        if self._rays is None:
            grid_rig = rig.feature_grid(self.stride)
            self._size = (grid_rig.width, grid_rig.height)
            self._rays = []
            for c in range(rig.num_cameras):
                cam = grid_rig.camera(c)
                f, valid = jax.jit(cam.unproject)(cam.pixel_grid())
                T_b_c = np.asarray(grid_rig.extrinsic(c).inverse().as_matrix(), np.float64)
                self._rays.append((np.asarray(f, np.float64), np.asarray(valid), T_b_c))
        return self._rays

    def __call__(self, rig: Rig, T_w_b, disps, conf, images) -> None:
        """A keyframe with its full-resolution images (colours: INTER_AREA to the grid)."""
        self._rig_rays(rig)
        cols = np.stack([cv2.resize(images[c], self._size, interpolation=cv2.INTER_AREA) for c in range(disps.shape[0])])
        self.add(rig, T_w_b, disps, conf, cols)

    def add(self, rig: Rig, T_w_b, disps, conf, colors) -> None:
        """A keyframe with its colours already on the grid (``stages.colors``), (C, h, w) uint8."""
        rays = self._rig_rays(rig)
        T_w_b = np.asarray(T_w_b, np.float64)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = gauge.quat_to_matrix(T_w_b[:4]), T_w_b[4:]
        for c in range(disps.shape[0]):
            f, valid, T_b_c = rays[c]
            ok = (conf[c] > self.min_conf) & (disps[c] > 1e-3) & valid
            if not ok.any():
                continue
            p_c = f[ok] / disps[c][ok][:, None]
            T_w_c = T @ T_b_c
            self.points.append(p_c @ T_w_c[:3, :3].T + T_w_c[:3, 3])
            self.colors.append(np.repeat(np.asarray(colors[c])[ok][:, None], 3, 1))

    def arrays(self):
        if not self.points:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
        return np.concatenate(self.points).astype(np.float32), np.concatenate(self.colors).astype(np.uint8)


class Progress:
    """One updating line on stderr: frames, keyframes, frames per second."""

    def __init__(self, total: int, enabled: bool = True, every: int = 10):
        self.total, self.enabled, self.every = total, enabled and total > 0, every
        self.t0 = time.perf_counter()

    def __call__(self, k: int, keyframes: int) -> None:
        if not self.enabled or (k % self.every and k != self.total):
            return
        dt = time.perf_counter() - self.t0
        w = 30
        n = int(w * k / self.total)
        sys.stderr.write(f"\r[{'#' * n}{'.' * (w - n)}] {k}/{self.total} frames, {keyframes} keyframes, {k / max(dt, 1e-9):.1f} fps")
        if k == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _resize(images: np.ndarray, order, size) -> np.ndarray:
    W, H = size
    out = np.empty((len(order), H, W), np.uint8)
    for i, c in enumerate(order):
        img = images[c]
        out[i] = img if img.shape == (H, W) else cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    return out


def _catmull_rom(t: np.ndarray, p: np.ndarray, tq: float) -> np.ndarray:
    """Centripetal-free (uniform-in-time) Catmull-Rom position at ``tq`` through knots (t, p)."""
    k = int(np.clip(np.searchsorted(t, tq) - 1, 0, len(t) - 2))
    t1, t2 = t[k], t[k + 1]
    p1, p2 = p[k], p[k + 1]
    m1 = (p2 - p[k - 1]) / (t2 - t[k - 1]) if k > 0 else (p2 - p1) / (t2 - t1)
    m2 = (p[k + 2] - p1) / (t[k + 2] - t1) if k + 2 < len(t) else (p2 - p1) / (t2 - t1)
    s = (tq - t1) / (t2 - t1)
    h = t2 - t1
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * p1 + h10 * h * m1 + h01 * p2 + h11 * h * m2


def _imu_fill(Ta: jaxlie.SE3, Tb: jaxlie.SE3, d_af: np.ndarray, d_ab: np.ndarray, g: np.ndarray):
    """Frame f between keyframes a and b from the IMU deltas a→f and a→b (``fill_trajectory``)."""
    Ra, pa, pb = np.asarray(Ta.rotation().as_matrix()), np.asarray(Ta.translation()), np.asarray(Tb.translation())
    dt_ab, dt_af = d_ab[7], d_af[7]
    v_a = (pb - pa - 0.5 * g * dt_ab**2 - Ra @ d_ab[4:7]) / max(dt_ab, 1e-9)
    p = pa + v_a * dt_af + 0.5 * g * dt_af**2 + Ra @ d_af[4:7]
    R_pred_b = Ta.rotation() @ jaxlie.SO3(jnp.asarray(d_ab[:4]))
    alpha = dt_af / max(dt_ab, 1e-9)
    R = Ta.rotation() @ jaxlie.SO3(jnp.asarray(d_af[:4])) @ jaxlie.SO3.exp(alpha * (R_pred_b.inverse() @ Tb.rotation()).log())
    return R, p




@dataclasses.dataclass
class RunResult:
    trajectory: Trajectory  # every frame processed
    keyframes: Trajectory
    points: np.ndarray  # (P, 3) world
    colors: np.ndarray  # (P, 3) uint8
    stats: dict
    relative_poses: list  # RelativePose of every keyframe to each newer keyframe it shared edges with
    state: object  # the final SlamState (device)
    loops: list | None = None  # accepted loops (backend runs only), dicts of ``Backend.loop_rows``


@dataclasses.dataclass
class RelativePose:
    """Backend input: T_ij (body j in body i, wxyz_xyz) with its covariance (jaxlie [v, ω])."""

    key_i: int
    key_j: int
    T_ij: np.ndarray
    cov: np.ndarray
    n_residuals: int


# ------------------------------------------------------------------------------------------
# providers and the model
# ------------------------------------------------------------------------------------------
def make_provider(name: str, seq: Sequence, prep: Prepared, weights: str | None = None, **kw):
    """(provider, params) for ``name`` (classical | oracle | rft)."""
    cfg = prep.cfg
    # conf_scale: a factor on every confidence, per target camera (traced; differentiable).
    params: dict = {"conf_scale": jnp.ones((prep.rig.num_cameras,), jnp.float32)}
    if name == "classical":
        from bamf_jax.flow.classical import ClassicalFlow, ClassicalProvider

        # Warm start where the prediction is trustworthy (VIO: the gyroscope predicts the
        # rotation); see the classical provider's docs for the measurements.
        warm = cfg.mode == "vio" if cfg.flow_warm_start is None else cfg.flow_warm_start
        flow = ClassicalFlow(lens_masks(prep.rig), stride=cfg.stride, **{"warm_start": warm, **kw})
        return ClassicalProvider(flow), params
    if name == "oracle":
        from bamf_jax.flow.oracle import OracleProvider

        if seq.ground_truth is None or not seq.has_depth:
            raise ValueError(f"--flow oracle needs ground-truth poses and depth maps; {seq.name} has "
                             f"{'no ground truth' if seq.ground_truth is None else 'no depth maps'}")
        return OracleProvider(stride=cfg.stride, **kw), params
    if name == "rft":
        from bamf_jax import rft
        from bamf_jax.flow.rft import RftProvider

        if weights is None:
            raise ValueError("--flow rft needs --weights (a file written by `bamf convert droid.pth OUT`)")
        W, H = cfg.image_size
        if W < 128 or H < 128:
            raise ValueError(f"--flow rft: image size {W}x{H} must be at least 128x128 (a 16x16 feature grid)")
        params["rft"] = rft.load_params(weights)
        return RftProvider(**kw), params
    raise ValueError(f"unknown flow provider {name!r}: choose classical, oracle or rft")


def build(seq: Sequence, cfg: SlamConfig, flow: str = "classical", weights: str | None = None,
          provider_kw: dict | None = None) -> tuple[SlamModel, dict, Prepared]:
    """Validate the inputs and build (model, params, prepared rig) before any work."""
    prep = prepare(seq, cfg)
    provider, params = make_provider(flow, seq, prep, weights, **(provider_kw or {}))
    model = build_model(prep.cfg, prep.rig, prep.num_depth, prep.stereo_pairs, prep.cross_pairs,
                        prep.noise if prep.cfg.mode == "vio" else None, provider)
    return model, params, prep


# ------------------------------------------------------------------------------------------
# inputs
# ------------------------------------------------------------------------------------------
class FrameSource:
    """Host-side reader of a sequence into ``FrameIn`` chunks (numpy)."""

    def __init__(self, seq: Sequence, model: SlamModel, prep: Prepared, oracle: bool, frames: int):
        self.seq, self.model, self.prep, self.oracle, self.F = seq, model, prep, oracle, frames
        self.t0_ns = int(seq.frame_ts_ns[0])
        self.last_imu_ns: int | None = None
        self.imu_dropped = 0
        self.io_s = 0.0

    def frame(self, k: int) -> dict:
        t = time.perf_counter()
        d = self.model.dims
        seq = self.seq
        out = {
            "valid": np.bool_(True), "index": np.int32(k),
            "ts": stamps_from_ns(seq.frame_ts_ns[k], self.t0_ns),
            "images": _resize(seq.images(k), self.prep.order, self.prep.cfg.image_size),
            "force_keyframe": np.bool_(k == self.F - 1),
        }
        M = d.imu_frame
        ts = np.zeros((M, 2), np.int32)
        g = np.zeros((M, 3), np.float32)
        a = np.zeros((M, 3), np.float32)
        n = 0
        if self.model.vio:
            imu = seq.imu_between(k)
            keep = imu.ts_ns > (self.last_imu_ns if self.last_imu_ns is not None else np.iinfo(np.int64).min)
            its, ig, ia = imu.ts_ns[keep], imu.gyro[keep], imu.accel[keep]
            if len(its) > M:  # more samples since the last frame than a frame input holds
                self.imu_dropped += len(its) - M
                its, ig, ia = its[-M:], ig[-M:], ia[-M:]
            n = len(its)
            if n:
                ts[:n] = stamps_from_ns(its, self.t0_ns)
                g[:n], a[:n] = ig, ia
                self.last_imu_ns = int(its[-1])
        out.update(imu_ts=ts, imu_gyro=g, imu_accel=a, imu_count=np.int32(n))
        if self.oracle:
            out["gt_T_w_b"] = pose_at(seq.ground_truth, int(seq.frame_ts_ns[k])).astype(np.float32)
            out["gt_ranges"] = np.asarray(seq.depth(k), np.float32)[np.asarray(self.prep.order)]
        self.io_s += time.perf_counter() - t
        return out

    @staticmethod
    def padding_like(fr: dict) -> dict:
        out = {k: np.zeros_like(v) for k, v in fr.items()}
        out["index"] = np.int32(-1)
        return out

    def chunk(self, start: int, size: int) -> FrameIn:
        frames = [self.frame(k) for k in range(start, min(start + size, self.F))]
        while len(frames) < size:
            frames.append(self.padding_like(frames[0]))
        return stack_frames(frames)


def stack_frames(frames: list[dict]) -> FrameIn:
    stacked = {k: np.stack([f[k] for f in frames]) for k in frames[0]}
    return FrameIn(**stacked)


# ------------------------------------------------------------------------------------------
# outputs: records -> trajectory, keyframes, relative poses, map
# ------------------------------------------------------------------------------------------
@dataclasses.dataclass
class FrameRecord:
    """Host record of every frame: its pose relative to a reference keyframe (translation in the
    units of the initial gauge, i.e. divided by ``gauge_scale`` at emission)."""

    index: int
    ts_ns: int
    ref_key: int
    T_ref_frame: np.ndarray  # (7,) wxyz_xyz
    is_keyframe: bool
    imu_predicted: bool = False
    imu_delta: np.ndarray | None = None  # (11,) [ΔR wxyz, Δp, Δv, Δt]


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def compose_se3(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A ∘ B of two wxyz_xyz poses (numpy float64)."""
    R = gauge.quat_to_matrix(A[:4])
    q = _quat_mul(A[:4], B[:4])
    return np.concatenate([q / np.linalg.norm(q), R @ B[4:] + A[4:]])


def compose_delta(d_am: np.ndarray, d_mf: np.ndarray) -> np.ndarray:
    """IMU deltas a→m then m→f -> a→f (Forster eq. 33 chained; [ΔR wxyz, Δp, Δv, Δt])."""
    R_am = gauge.quat_to_matrix(d_am[:4])
    dt_mf = d_mf[10]
    q = _quat_mul(d_am[:4], d_mf[:4])
    dp = d_am[4:7] + d_am[7:10] * dt_mf + R_am @ d_mf[4:7]
    dv = d_am[7:10] + R_am @ d_mf[7:10]
    return np.concatenate([q / np.linalg.norm(q), dp, dv, [d_am[10] + dt_mf]])


class Records:
    """What the filler and the outputs read (``fill_trajectory``): frame records, keyframe poses
    and stamps in the final world, whether the IMU is initialised, gravity."""

    def __init__(self, seq: Sequence, model: SlamModel):
        self.seq, self.model = seq, model
        self.frames: list[FrameRecord] = []
        self._by_ref: dict[int, list[FrameRecord]] = {}
        self._by_index: dict[int, FrameRecord] = {}
        self.retired: list[dict] = []
        self.messages: list[str] = []
        self.inertial = False
        self.gravity_w = np.array([0.0, 0.0, -model.cfg.gravity])
        self.poses: dict[int, np.ndarray] = {}
        self.gauge_scale = 1.0
        self.former_keyframes: set[int] = set()  # culled keyframes (knots of the VO filler)

    def _add(self, fr: FrameRecord):
        self.frames.append(fr)
        self._by_index[fr.index] = fr
        self._by_ref.setdefault(fr.ref_key, []).append(fr)

    def _message(self, text: str):
        if len(self.messages) < 50 and text not in self.messages:
            self.messages.append(text)

    def absorb(self, outs) -> None:
        """Fold a chunk of ``FrameOut`` (numpy, leading frame axis) into the records."""
        ts_ns = self.seq.frame_ts_ns
        for k in range(outs.valid.shape[0]):
            if not outs.valid[k]:
                continue
            g = float(outs.gauge_scale[k])
            T = np.asarray(outs.T_ref_frame[k], np.float64).copy()
            T[4:] /= g
            idx = int(outs.index[k])
            delta = np.asarray(outs.imu_delta[k], np.float64) if outs.imu_delta_valid[k] else None
            self._add(FrameRecord(idx, int(ts_ns[idx]), int(outs.ref_key[k]), T, bool(outs.is_keyframe[k]),
                                  bool(outs.imu_predicted[k]), delta))
            r = jax.tree.map(lambda x: x[k], outs.retired)
            if r.valid:
                self.retired.append({f: jax.tree.map(np.asarray, getattr(r, f)) for f in r.__dataclass_fields__})
            if outs.cull_valid[k]:
                self._cull(int(outs.cull_key[k]), int(outs.cull_ref[k]), np.asarray(outs.cull_T_ref_m[k], np.float64), g,
                           np.asarray(outs.cull_delta[k], np.float64) if outs.cull_delta_valid[k] else None)
            if outs.status[k]:
                from bamf_jax.ba import status_names

                self._message(f"keyframe {idx}: BA status {'|'.join(status_names(int(outs.status[k])))}")
            code = int(outs.init_status[k])
            if code >= 0:
                from bamf_jax.imu import InitStatus

                if code == 100:
                    self._message(f"IMU initialisation at frame {idx} rejected as implausible (bias or scale limits)")
                elif code != int(InitStatus.OK):
                    self._message(f"IMU initialisation at frame {idx}: {InitStatus(code).name}; retrying at the next keyframe")
            if outs.imu_rejected[k]:
                self._message(f"frame {idx}: IMU gap or too few samples since the last keyframe; predicted without the IMU")

    def _cull(self, m: int, a: int, T_a_m: np.ndarray, g: float, d_am):
        """Keyframe m left the window as the middle of a, m, b: m's own record becomes an
        ordinary frame of a at its optimised pose, and every record that referred to m refers
        to a (pose and IMU delta composed with a → m)."""
        T_a_m = T_a_m.copy()
        T_a_m[4:] /= g
        own = self._by_index[m]  # m's record: a keyframe record, referring to the keyframe before it
        if own.ref_key != a:
            self._by_ref[own.ref_key].remove(own)
            self._by_ref.setdefault(a, []).append(own)
        own.ref_key, own.T_ref_frame, own.is_keyframe = a, T_a_m, False
        own.imu_delta = None if d_am is None else d_am.copy()
        self.former_keyframes.add(m)
        moved = self._by_ref.pop(m, [])
        for fr in moved:
            fr.T_ref_frame = compose_se3(T_a_m, fr.T_ref_frame)
            fr.imu_delta = None if (d_am is None or fr.imu_delta is None) else compose_delta(d_am, fr.imu_delta)
            fr.ref_key = a
        self._by_ref.setdefault(a, []).extend(moved)

    def finish(self, state) -> None:
        """The final state: the keyframes still in the window, and every keyframe pose in the
        final world."""
        st = jax.device_get(state)
        G_final = (float(st.gauge_scale), np.asarray(st.gauge_R), np.asarray(st.gauge_t))
        self.gauge_scale = G_final[0]
        for f in self.frames:
            f.T_ref_frame = f.T_ref_frame.copy()
            f.T_ref_frame[4:] *= self.gauge_scale
        n = int(st.n)
        live_keys = {int(k) for k in st.key[:n]}
        for p in range(n):
            rel_ok = np.array([bool(v) and int(kj) in live_keys for v, kj in zip(st.rel_valid[p], st.rel_key_j[p])])
            nxt = min(p + 1, st.key.shape[0] - 1)
            self.retired.append({
                "valid": True, "key": st.key[p], "T_w_b": st.T_w_b[p], "v": st.v[p], "bias": st.bias[p],
                "pim": jax.tree.map(lambda x: np.asarray(x[nxt]), st.pim),
                "pim_valid": bool(st.pim_valid[nxt] and st.inertial and p + 1 < n), "pim_key_j": st.key[nxt],
                "disps": st.disps[p], "conf": st.conf[p],
                "colors": None, "images": st.images[p], "rel_valid": rel_ok, "rel_key_j": st.rel_key_j[p],
                "rel_T": st.rel_T[p], "rel_cov": st.rel_cov[p], "rel_m": st.rel_m[p], "gauge_scale": G_final[0],
                "gauge_R": G_final[1], "gauge_t": G_final[2],
            })
        self.relative_poses = []
        for r in self.retired:
            s, R, t = gauge.relative_correction(G_final, (float(r["gauge_scale"]), r["gauge_R"], r["gauge_t"]))
            r["T_w_b"] = gauge.correct_pose(np.asarray(r["T_w_b"], np.float64), s, R, t)
            r["disps"] = np.asarray(r["disps"], np.float32) / s
            self.poses[int(r["key"])] = r["T_w_b"]
            D = np.diag([s, s, s, 1.0, 1.0, 1.0])
            for k in np.flatnonzero(np.asarray(r["rel_valid"])):
                T_ij = np.asarray(r["rel_T"][k], np.float64).copy()
                T_ij[4:] *= s
                self.relative_poses.append(RelativePose(int(r["key"]), int(r["rel_key_j"][k]), T_ij,
                                                        D @ np.asarray(r["rel_cov"][k], np.float64) @ D, int(r["rel_m"][k])))
        self.inertial = bool(st.inertial)

    def keyframe_poses(self) -> dict[int, np.ndarray]:
        return dict(self.poses)

    def keyframe_stamps(self) -> dict[int, int]:
        return {k: int(self.seq.frame_ts_ns[k]) for k in self.poses}


def fill_trajectory(rec: Records, former_keyframes: set[int] | frozenset = frozenset()) -> Trajectory:
    """Pose of every frame from the optimised keyframes (DROID's trajectory filler, §e.7).

    * Once the IMU is initialised, a frame with preintegrated IMU from its reference keyframe a
      is propagated from a's *final* pose with the velocity that makes the same propagation reach
      the next keyframe b exactly, v_a = (p_b − p_a − ½ g Δt_ab² − R_a Δp_ab) / Δt_ab, and the
      rotation R_a ΔR_af is corrected by the fraction α = Δt_af / Δt_ab of b's rotation mismatch.
    * A frame whose pose was predicted by IMU propagation without such a pair keeps that
      prediction relative to a, corrected by the fraction (in time) of the correction the next
      keyframe received from the optimisation.
    * Otherwise (VO, or no IMU): positions on a cubic Hermite (Catmull-Rom) curve through the
      keyframe positions, rotations interpolated on SO(3). The knots include the keyframes
      culled from the window (``former_keyframes``: frame indices that were keyframes once), at
      the pose they had when culled relative to their reference keyframe: a culled keyframe is
      the middle of three whose outer two look alike, so the path went out and back between
      them, and interpolating over it cut the corner (TUM-VI rig, 20 s VO at 128 px: 17 cm).
    """
    kf_pose = rec.keyframe_poses()
    kf_ts = rec.keyframe_stamps()
    knot_pose, knot_ts = dict(kf_pose), dict(kf_ts)
    for fr in rec.frames:
        if fr.index in former_keyframes and fr.index not in kf_pose and fr.ref_key in kf_pose:
            T = jaxlie.SE3(jnp.asarray(kf_pose[fr.ref_key], jnp.float32)) @ jaxlie.SE3(jnp.asarray(fr.T_ref_frame, jnp.float32))
            knot_pose[fr.index], knot_ts[fr.index] = np.asarray(T.wxyz_xyz, np.float64), fr.ts_ns
    keys = sorted(knot_pose, key=lambda k: knot_ts[k])
    kt = np.array([knot_ts[k] for k in keys], np.float64) * 1e-9
    kp = np.array([knot_pose[k][4:] for k in keys])
    next_pred: dict[int, FrameRecord] = {}
    for fr in rec.frames:
        if fr.is_keyframe and fr.ref_key != fr.index:
            next_pred.setdefault(fr.ref_key, fr)

    def d8(d):  # [ΔR, Δp, Δt] for _imu_fill
        return np.concatenate([d[:7], d[10:11]])

    ts, poses = [], []
    for fr in sorted(rec.frames, key=lambda f: f.ts_ns):
        if fr.is_keyframe and fr.index in kf_pose:
            T = kf_pose[fr.index]
        else:
            Ta = jaxlie.SE3(jnp.asarray(kf_pose[fr.ref_key], jnp.float32))
            nxt = next_pred.get(fr.ref_key)
            alpha = 0.0 if nxt is None else (fr.ts_ns - kf_ts[fr.ref_key]) / max(nxt.ts_ns - kf_ts[fr.ref_key], 1)
            if (rec.inertial and fr.imu_delta is not None and nxt is not None and nxt.imu_delta is not None
                    and nxt.index in kf_pose):
                R, p = _imu_fill(Ta, jaxlie.SE3(jnp.asarray(kf_pose[nxt.index], jnp.float32)), d8(fr.imu_delta),
                                 d8(nxt.imu_delta), rec.gravity_w)
            elif fr.imu_predicted:
                pred = Ta @ jaxlie.SE3(jnp.asarray(fr.T_ref_frame, jnp.float32))
                R, p = pred.rotation(), np.asarray(pred.translation())
                if nxt is not None and nxt.index in kf_pose:
                    pred_b = Ta @ jaxlie.SE3(jnp.asarray(nxt.T_ref_frame, jnp.float32))
                    Tb = jaxlie.SE3(jnp.asarray(kf_pose[nxt.index], jnp.float32))
                    R = R @ jaxlie.SO3.exp(alpha * (pred_b.rotation().inverse() @ Tb.rotation()).log())
                    p = p + alpha * (np.asarray(Tb.translation()) - np.asarray(pred_b.translation()))
            else:
                tq = fr.ts_ns * 1e-9
                k = int(np.clip(np.searchsorted(kt, tq) - 1, 0, len(kt) - 1))
                if k + 1 < len(kt):
                    Ra = jaxlie.SE3(jnp.asarray(knot_pose[keys[k]], jnp.float32)).rotation()
                    Rb = jaxlie.SE3(jnp.asarray(knot_pose[keys[k + 1]], jnp.float32)).rotation()
                    a = (tq - kt[k]) / (kt[k + 1] - kt[k])
                    R = Ra @ jaxlie.SO3.exp(a * (Ra.inverse() @ Rb).log())
                    p = _catmull_rom(kt, kp, tq)
                else:
                    pred = Ta @ jaxlie.SE3(jnp.asarray(fr.T_ref_frame, jnp.float32))
                    R, p = pred.rotation(), np.asarray(pred.translation())
            T = np.concatenate([np.asarray(R.wxyz, np.float64), np.asarray(p, np.float64)])
        ts.append(fr.ts_ns)
        poses.append(T)
    return Trajectory(np.asarray(ts, np.int64), np.asarray(poses, np.float64))


def map_points(rec: Records, prep: Prepared, model: SlamModel):
    """Coloured points of the confident depth cells of every keyframe, in the final world."""
    sink = MapAccumulator(stride=model.cfg.stride)
    for r in rec.retired:
        if r["colors"] is None:  # still in the window at the end: colours from its images
            sink(prep.rig, r["T_w_b"], r["disps"], np.asarray(r["conf"]), np.asarray(r["images"]))
        else:
            sink.add(prep.rig, r["T_w_b"], r["disps"], np.asarray(r["conf"]), np.asarray(r["colors"]))
    return sink.arrays()


# ------------------------------------------------------------------------------------------
# run
# ------------------------------------------------------------------------------------------
def run(seq: Sequence, cfg: SlamConfig, flow: str = "classical", weights: str | None = None, progress: bool = True,
        max_frames: int | None = None, provider_kw: dict | None = None, chunk: int = 16,
        stop: Callable[[], bool] | None = None, model_params=None, backend=None) -> RunResult:
    """Run the system over ``seq`` (see the module doc). ``stop``: polled between chunks; when
    it returns True the run ends early and the result is partial (``stats["complete"]``).
    ``backend``: a ``bamf_jax.backend.BackendConfig`` to close loops (SLAM), else odometry."""
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"max_frames={max_frames} must be >= 1")
    if chunk < 1:
        raise ValueError(f"chunk={chunk} must be >= 1")
    if model_params is None:
        model, params, prep = build(seq, cfg, flow, weights, provider_kw)
    else:
        model, params, prep = model_params
    F = len(seq) if max_frames is None else min(len(seq), max_frames)
    src = FrameSource(seq, model, prep, oracle=flow == "oracle", frames=F)
    rec = Records(seq, model)
    bk = None
    if backend is not None:
        from bamf_jax.backend import Backend

        bk = Backend(backend, prep.rig, model.dims.C, prep.cfg.stride, model.dims.N, inertial=model.vio,
                     gravity=model.cfg.gravity)
    bar = Progress(F, progress, every=1)
    t_start = time.perf_counter()
    state = None
    device_s = 0.0
    done = 0
    first_chunk_s = None
    chunk_times: list[tuple[float, int, int]] = []
    failure = None
    for start in range(0, F, chunk):
        frames = src.chunk(start, chunk)
        if state is None:
            state = init_state(model, params, jax.tree.map(lambda x: x[0], frames))
        t = time.perf_counter()
        frames = jax.device_put(frames)
        state, outs = _scan(model, params, state, frames)
        outs = jax.device_get(outs)
        host_call.raise_pending()  # a host stage (DIS) that failed inside the step
        dt = time.perf_counter() - t
        device_s += dt
        if first_chunk_s is None:
            first_chunk_s = dt
        else:  # (seconds, keyframes, other frames) of each chunk after the compiling one
            kf = int(np.sum(np.asarray(outs.is_keyframe) & np.asarray(outs.valid)))
            chunk_times.append((dt, kf, int(np.sum(np.asarray(outs.valid))) - kf))
        n_ret = len(rec.retired)
        rec.absorb(outs)
        if bk is not None:
            state = bk.after_chunk(rec.retired[n_ret:], state)
        for r in rec.retired[n_ret:]:
            r.pop("images", None)  # the store keeps them (backend runs); the map needs the colours only
        done = min(start + chunk, F)
        bar(done, int(np.sum([f.is_keyframe for f in rec.frames])))
        T_last, ev = jax.device_get((state.T_w_b, state.events))
        if ev[EV["flow_non_finite"]]:
            failure = (f"frames {start}..{done - 1}: the {model.provider.name} provider returned non-finite correspondence "
                       "weights or targets")
            break
        if not np.isfinite(T_last).all():
            failure = f"frames {start}..{done - 1}: a keyframe pose became non-finite"
            break
        if stop is not None and done < F and stop():
            break
    wall = time.perf_counter() - t_start
    return _result(seq, model, prep, flow, rec, src, state, dict(done=done, F=F, failure=failure, wall=wall, chunk=chunk,
                                                                  device_s=device_s, first_chunk_s=first_chunk_s,
                                                                  chunk_times=chunk_times), bk)


def split_frame_times(chunk_times: list[tuple[float, int, int]]) -> dict | None:
    """Keyframe and non-keyframe milliseconds (the paper's runtime table) from the chunks'
    wall times: a frame runs inside a scanned chunk, so its own time is not observable; the
    least-squares fit of ``t_chunk = n_kf · t_kf + n_other · t_other`` over the chunks after the
    first (which compiles) separates the two, with non-negative times. None when the chunks
    do not separate them (fewer than 3, or keyframe counts that never vary relative to the
    chunk size)."""
    if len(chunk_times) < 3:
        return None
    A = np.array([[k, o] for _, k, o in chunk_times], np.float64)
    b = np.array([t for t, _, _ in chunk_times], np.float64)
    if np.linalg.matrix_rank(A) < 2:
        return None
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    if x[0] < 0 or x[1] < 0:  # the non-negative solution lies on a boundary: one time alone
        x = np.array([max(b @ A[:, 0] / (A[:, 0] @ A[:, 0]), 0.0), 0.0]) if x[1] < 0 else \
            np.array([0.0, max(b @ A[:, 1] / (A[:, 1] @ A[:, 1]), 0.0)])
    resid = b - A @ x
    return {"keyframe": 1e3 * float(x[0]), "non_keyframe": 1e3 * float(x[1]), "chunks": len(chunk_times),
            "rms_residual_ms_per_chunk": 1e3 * float(np.sqrt(np.mean(resid ** 2))),
            "method": "least squares over the chunks' wall times after the first"}


def _result(seq, model, prep, flow, rec: Records, src: FrameSource, state, r: dict, bk=None) -> RunResult:
    """The outputs of one sequence from its records and final state (host)."""
    done, F, wall, chunk, first_chunk_s = r["done"], r["F"], r["wall"], r["chunk"], r["first_chunk_s"]
    rec.finish(state)
    if bk is not None and r["failure"] is None:
        t_final = time.perf_counter()
        # The final global optimisation over every keyframe; its poses (and depth maps) replace
        # the gauge-corrected records (the store is already in the final world).
        n_win = int(jax.device_get(state.n))
        bk.finish(rec.retired[len(rec.retired) - n_win:], state)
        P = bk.poses()
        for rr in rec.retired:
            k = int(rr["key"])
            if k in P:
                rr["T_w_b"] = P[k]
                rr["disps"] = np.asarray(bk.store.disps[bk.store.index[k]])
        rec.poses.update(P)
        if bk.scale != 1.0:  # the final optimisation rescaled the map (BackendConfig.final_scale):
            for f in rec.frames:  # the frames' poses relative to their keyframes scale with it
                f.T_ref_frame = f.T_ref_frame.copy()
                f.T_ref_frame[4:] *= bk.scale
        wall += time.perf_counter() - t_final  # the final global optimisation is part of the run
    traj = fill_trajectory(rec, rec.former_keyframes)
    kf_pose, kf_ts = rec.keyframe_poses(), rec.keyframe_stamps()
    keys = sorted(kf_pose, key=lambda k: kf_ts[k])
    keyframes = Trajectory(np.array([kf_ts[k] for k in keys], np.int64), np.array([kf_pose[k] for k in keys]))
    points, colors = map_points(rec, prep, model)
    st = jax.device_get(state)
    events = {name: int(v) for name, v in zip(EVENTS, st.events) if int(v)}
    if src.imu_dropped:
        events["imu_samples_dropped"] = src.imu_dropped
    steady = max(wall - (first_chunk_s or 0.0), 1e-9)
    stats = {
        "sequence": seq.name,
        "complete": done == F and r["failure"] is None,
        "frames_processed": done,
        "failure": r["failure"],
        "frames": F,
        "keyframes": len(keys),
        "keyframe_ratio": len(keys) / max(done, 1),
        "wall_s": wall,
        "fps": done / max(wall, 1e-9),
        "fps_after_first_chunk": (done - min(chunk, done)) / steady if done > chunk else None,
        "timing_s": {"io": src.io_s, "device": r["device_s"], "first_chunk_incl_compile": first_chunk_s},
        "timing_ms_per_frame": {"io": 1e3 * src.io_s / max(done, 1), "device": 1e3 * r["device_s"] / max(done, 1)},
        "timing_ms_keyframe_split": split_frame_times(r.get("chunk_times", [])),
        "chunk": chunk,
        "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "mode": prep.cfg.mode,
        "flow": flow,
        "imu_initialized": bool(st.inertial),
        "imu_init": None if not bool(st.inertial) else {
            "scale": float(st.init_scale), "gravity_rotation_wxyz": np.asarray(st.init_R_w_g).tolist(),
            "bias": np.asarray(st.init_bias).tolist(), "keyframe": int(st.init_key), "static_start": bool(st.init_static)},
        "events": events,
        "messages": rec.messages[:50],
        "relative_pose_factors": len(rec.relative_poses),
        "backend": None if bk is None else bk.stats(),
        "map_points": int(len(points)),
        "input_warnings": dict(getattr(seq.warnings, "counts", {}) or {}),
        "config": dataclasses.asdict(prep.cfg),
    }
    loops = None if bk is None else [
        {**row, "t_a_ns": int(seq.frame_ts_ns[row["key_a"]]), "t_b_ns": int(seq.frame_ts_ns[row["key_b"]])}
        for row in bk.loop_rows()]
    return RunResult(traj, keyframes, points, colors, stats, rec.relative_poses, state, loops)


def run_batch(seqs: list[Sequence], cfg: SlamConfig, flow: str = "oracle", weights: str | None = None,
              progress: bool = True, provider_kw: dict | None = None, chunk: int = 16,
              devices: list | None = None) -> list[RunResult]:
    """Several sequences of one rig and image size at once (see the module doc): ``vmap`` over
    the state and the frames, the batch axis sharded over ``devices`` (default: every local
    device, when the batch divides evenly). Returns one ``RunResult`` per sequence, equal to
    what ``run`` gives for it alone."""
    if not seqs:
        raise ValueError("run_batch: no sequences")
    built = [build(s, cfg, flow, weights, provider_kw) for s in seqs]
    model, params, prep = built[0]
    for (m, _, _), s in zip(built[1:], seqs[1:]):
        same = jax.tree.structure(m) == jax.tree.structure(model) and all(
            np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(jax.tree.leaves(m), jax.tree.leaves(model)))
        if not same:
            raise ValueError(f"run_batch: sequence {s.name} has another rig, calibration or image size than "
                             f"{seqs[0].name}; a batch shares one model")
    B = len(seqs)
    srcs = [FrameSource(s, model, prep, oracle=flow == "oracle", frames=len(s)) for s in seqs]
    recs = [Records(s, model) for s in seqs]
    F_max = max(len(s) for s in seqs)
    devices = list(jax.local_devices()) if devices is None else list(devices)
    sharding = None
    if len(devices) > 1 and B % len(devices) == 0:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        sharding = NamedSharding(Mesh(np.asarray(devices), ("batch",)), PartitionSpec("batch"))
    scan_b = _batched_scan()
    bar = Progress(F_max, progress, every=1)
    t_start = time.perf_counter()
    state, device_s, first_chunk_s = None, 0.0, None
    for start in range(0, F_max, chunk):
        chunks = []
        for src in srcs:
            if start < src.F:
                chunks.append(src.chunk(start, chunk))
            else:  # this sequence is done: invalid frames
                fr = src.chunk(src.F - 1, 1)
                one = jax.tree.map(lambda x: x[0], fr)
                pad = FrameSource.padding_like({k: v for k, v in one.__dict__.items() if v is not None})
                chunks.append(stack_frames([pad] * chunk))
        frames = jax.tree.map(lambda *x: np.stack(x), *chunks)
        if state is None:
            state = jax.tree.map(lambda *x: jnp.stack(x), *[
                init_state(model, params, jax.tree.map(lambda x: x[b, 0], frames)) for b in range(B)])
            if sharding is not None:
                state = jax.device_put(state, sharding)
        t = time.perf_counter()
        frames = jax.device_put(frames, sharding) if sharding is not None else jax.device_put(frames)
        state, outs = scan_b(model, params, state, frames)
        outs = jax.device_get(outs)
        host_call.raise_pending()
        dt = time.perf_counter() - t
        device_s += dt
        first_chunk_s = dt if first_chunk_s is None else first_chunk_s
        for b in range(B):
            recs[b].absorb(jax.tree.map(lambda x: x[b], outs))
        bar(min(start + chunk, F_max), 0)
    wall = time.perf_counter() - t_start
    results = []
    for b, (seq, src, rec) in enumerate(zip(seqs, srcs, recs)):
        st_b = jax.tree.map(lambda x: x[b], state)
        r = _result(seq, model, prep, flow, rec, src, st_b, dict(done=src.F, F=src.F, failure=None, wall=wall, chunk=chunk,
                                                                device_s=device_s, first_chunk_s=first_chunk_s))
        r.stats["batch"] = {"size": B, "devices": len(devices) if sharding is not None else 1, "wall_s": wall,
                            "frames_per_s_total": sum(x.F for x in srcs) / max(wall, 1e-9)}
        results.append(r)
    return results


_BATCHED = None


def _batched_scan():
    """``scan_frames`` vmapped over the batch axis of the state and frames, jitted (once)."""
    global _BATCHED
    if _BATCHED is None:
        _BATCHED = jax.jit(jax.vmap(scan_frames, in_axes=(None, None, 0, 0)))
    return _BATCHED


def write_outputs(result: RunResult, out: str | Path) -> dict[str, Path]:
    """``trajectory.txt``, ``keyframes.txt``, ``map.ply``, ``stats.json`` in ``out`` (atomic each)."""
    from bamf_jax.io import write_tum
    from bamf_jax.io.outputs import write_json, write_ply

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {n: out / n for n in ("trajectory.txt", "keyframes.txt", "map.ply", "stats.json")}
    write_tum(paths["trajectory.txt"], result.trajectory, header="bamf_jax trajectory: t x y z qx qy qz qw (body in world)")
    write_tum(paths["keyframes.txt"], result.keyframes, header="bamf_jax keyframes: t x y z qx qy qz qw (body in world)")
    write_ply(paths["map.ply"], result.points, result.colors)
    write_json(paths["stats.json"], result.stats)
    if result.loops is not None:
        paths["loops.txt"] = out / "loops.txt"
        write_loops(paths["loops.txt"], result)
    return paths


def write_loops(path: Path, result: RunResult) -> None:
    """``loops.txt``: one accepted loop per line: the stamps (ns) of its older and newer
    keyframe, the induced flow at detection, the median residual after refinement (grid px),
    the χ² value, the confident correspondences, the detector (frame_distance or appearance)
    and the normalised bag-of-words score (appearance loops; nan otherwise)."""
    from bamf_jax.io._atomic import write_text_atomic

    lines = ["# t_a_ns t_b_ns distance_px median_residual_px d2 correspondences detector score"]
    for lp in result.loops:
        lines.append(f"{lp['t_a_ns']} {lp['t_b_ns']} {lp['distance_px']:.3f} {lp['median_residual_px']:.4f} "
                     f"{lp['d2']:.3f} {lp['correspondences']} {lp['detector']} {lp.get('score', float('nan')):.3f}")
    write_text_atomic(path, "\n".join(lines) + "\n")
