"""Host records of a run: every frame relative to a keyframe, the retired keyframes, the relative-pose factors.

``Records.absorb(outs)`` folds a chunk of ``FrameOut`` into per-frame records (pose relative
to a reference keyframe, IMU delta) and retired-keyframe records, follows culls (a culled
keyframe becomes an ordinary frame of its neighbour), and keeps the run's messages.
``Records.finish(state)`` adds the keyframes still in the window and moves every record from
the gauge it was emitted in into the final world (``gauge.relative_correction``); the
trajectory filler (``slam.filler``) and the map (``slam.mapping``) read the result.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from bamf_jax.geometry import host_se3
from bamf_jax.io import Sequence
from bamf_jax.slam import gauge
from bamf_jax.slam.model import SlamModel
from bamf_jax.slam.state import ImuInitStatus, OptimizeStatus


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


@dataclasses.dataclass
class RelativePose:
    """Backend input: T_ij (body j in body i, wxyz_xyz) with its covariance (jaxlie [v, ω])."""

    key_i: int
    key_j: int
    T_ij: np.ndarray
    cov: np.ndarray
    n_residuals: int


def compose_delta(d_am: np.ndarray, d_mf: np.ndarray) -> np.ndarray:
    """IMU deltas a→m then m→f -> a→f (Forster eq. 33 chained; [ΔR wxyz, Δp, Δv, Δt])."""
    R_am = host_se3.quat_to_matrix(d_am[:4])
    dt_mf = d_mf[10]
    q = host_se3.quat_mul(d_am[:4], d_mf[:4])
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
        self.relative_poses: list[RelativePose] = []
        self.keyframes_seen = 0  # records that are keyframes now (culled ones are not): the progress line

    def _add(self, fr: FrameRecord):
        self.keyframes_seen += int(fr.is_keyframe)
        self.frames.append(fr)
        self._by_index[fr.index] = fr
        self._by_ref.setdefault(fr.ref_key, []).append(fr)

    def _message(self, text: str):
        if len(self.messages) < 50 and text not in self.messages:
            self.messages.append(text)

    def absorb(self, outs) -> list[dict]:
        """Fold a chunk of ``FrameOut`` (numpy, leading frame axis) into the records; returns
        the retired-keyframe records of the chunk, in order."""
        n_before = len(self.retired)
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
                self._message(f"keyframe {idx}: BA status {'|'.join(OptimizeStatus.names(int(outs.status[k])))}")
            init = ImuInitStatus(int(outs.init_status[k]))
            if init is ImuInitStatus.IMPLAUSIBLE:
                self._message(f"IMU initialisation at frame {idx} rejected as implausible (bias or scale limits)")
            elif init not in (ImuInitStatus.OK, ImuInitStatus.NOT_ATTEMPTED, ImuInitStatus.NO_DATA):
                self._message(f"IMU initialisation at frame {idx}: {init.name}; retrying at the next keyframe")
            if outs.imu_rejected[k]:
                self._message(f"frame {idx}: IMU gap or too few samples since the last keyframe; predicted without the IMU")
        return self.retired[n_before:]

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
        self.keyframes_seen -= int(own.is_keyframe)
        own.ref_key, own.T_ref_frame, own.is_keyframe = a, T_a_m, False
        own.imu_delta = None if d_am is None else d_am.copy()
        self.former_keyframes.add(m)
        moved = self._by_ref.pop(m, [])
        for fr in moved:
            fr.T_ref_frame = host_se3.compose(T_a_m, fr.T_ref_frame)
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

    def scale_frames(self, s: float) -> None:
        """Every frame's pose relative to its keyframe scaled by ``s`` (the map was rescaled)."""
        for f in self.frames:
            f.T_ref_frame = f.T_ref_frame.copy()
            f.T_ref_frame[4:] *= s
