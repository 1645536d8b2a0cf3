"""The keyframe store: every keyframe that left the frontend's window, on the host.

Entries are kept in one world: the frontend state's world at the last synchronisation
(``world``, a similarity gauge ``(s, R wxyz, t)`` like ``SlamState.gauge_*``). A record leaving
the window carries the gauge it was emitted in; :meth:`KeyframeStore.add` moves it into the
store's world. When the frontend changes its world (IMU initialisation), :meth:`sync` moves the
whole store with it; when the backend corrects the store, it moves the frontend by the same
rigid correction (``apply_gauge``) and :meth:`set_world` records the new gauge.

What one keyframe costs (``bytes_per_keyframe``): its pose (7 float64), velocity and biases,
the IMU interval to its successor (VIO, after the initialisation), the depth maps and
confidences at 1/8 resolution (C × h × w, float32 and float16), the images at the processing
size (cams × H × W uint8; loop edges compute flow on them) and its relative-pose factors
(key pair, 7 + 36 float64), and with appearance retrieval its ORB features (camera, pixel,
32-byte descriptor each) and bag-of-words vector (``K`` float32). The store grows linearly with keyframes and never touches the
device: a backend call moves only the poses (and the depth maps of the loop keyframes).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from bamf_jax.slam import gauge as G


def _scaled(T_ij: np.ndarray, cov: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """A relative pose (wxyz_xyz) and its [v, ω] covariance in a world scaled by ``s`` (new arrays)."""
    T = np.array(T_ij, np.float64)
    T[4:] *= s
    D = np.diag([s, s, s, 1.0, 1.0, 1.0])
    return T, D @ cov @ D


@dataclasses.dataclass
class RelFactor:
    """T_ij (body j in body i, wxyz_xyz; metric in the store's world) and its covariance in
    jaxlie's [v, ω] tangent, from ``m`` weighted residuals."""

    key_i: int
    key_j: int
    T_ij: np.ndarray
    cov: np.ndarray
    m: int
    kind: str = "odometry"  # or "loop"


class KeyframeStore:
    def __init__(self, C: int, h: int, w: int, cams: int, H: int, W: int, capacity: int = 256):
        self.C, self.h, self.w, self.cams, self.H, self.W = C, h, w, cams, H, W
        self.keys: list[int] = []
        self.index: dict[int, int] = {}
        self._T = np.zeros((capacity, 7))
        self._v = np.zeros((capacity, 3))
        self._bias = np.zeros((capacity, 6))
        self._disps = np.zeros((capacity, C, h, w), np.float32)
        self._conf = np.zeros((capacity, C, h, w), np.float16)
        self._images = np.zeros((capacity, cams, H, W), np.uint8)
        self.factors: list[RelFactor] = []
        self.features: list = []  # retrieval.Features per entry (empty without retrieval)
        self._bow = np.zeros((0, 0), np.float32)  # their BoW vectors, one row per entry
        # IMU to the successor: (Preintegrated with numpy leaves, key_j) per entry, or None
        self.imu: list = []
        self.world = (1.0, np.array([1.0, 0, 0, 0]), np.zeros(3))

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def T_w_b(self) -> np.ndarray:
        return self._T[: len(self)]

    @property
    def v(self) -> np.ndarray:
        return self._v[: len(self)]

    @property
    def bias(self) -> np.ndarray:
        return self._bias[: len(self)]

    @property
    def bows(self) -> np.ndarray:
        """(K, words) the entries' BoW vectors (retrieval), without a copy per query."""
        return self._bow[: len(self)]

    @property
    def disps(self) -> np.ndarray:
        return self._disps[: len(self)]

    @property
    def conf(self) -> np.ndarray:
        return self._conf[: len(self)]

    @property
    def images(self) -> np.ndarray:
        return self._images[: len(self)]

    def bytes_per_keyframe(self) -> int:
        return int(self.nbytes() / max(len(self), 1))

    def nbytes(self) -> int:
        n = len(self)
        arrays = sum(a[:n].nbytes for a in (self._T, self._v, self._bias, self._disps, self._conf, self._images))
        arrays += 8 * n  # keys
        arrays += sum(sum(np.asarray(x).nbytes for x in jax.tree.leaves(m[0])) for m in self.imu if m is not None)
        return int(arrays + len(self.factors) * (2 * 8 + (7 + 36) * 8 + 8) + sum(f.nbytes for f in self.features))

    def _grow(self) -> None:
        cap = 2 * self._T.shape[0]
        for name in ("_T", "_v", "_bias", "_disps", "_conf", "_images"):
            a = getattr(self, name)
            b = np.zeros((cap,) + a.shape[1:], a.dtype)
            b[: a.shape[0]] = a
            setattr(self, name, b)

    def add(self, r: dict, features=None) -> None:
        """A retired-keyframe record (``Retired`` fields as numpy, emission gauge included) and,
        with retrieval, its ``retrieval.Features`` (for every entry or for none)."""
        if (features is None) != (not self.features) and len(self):
            raise ValueError("KeyframeStore.add: features must be given for every entry or for none")
        s, R, t = G.relative_correction(self.world, (float(r["gauge_scale"]), r["gauge_R"], r["gauge_t"]))
        key = int(r["key"])
        if key in self.index:
            raise ValueError(f"keyframe {key} entered the store twice")
        if len(self) == self._T.shape[0]:
            self._grow()
        k = len(self)
        self._T[k] = G.correct_pose(np.asarray(r["T_w_b"], np.float64), s, R, t)
        self._v[k] = s * R @ np.asarray(r.get("v", np.zeros(3)), np.float64)
        self._bias[k] = np.asarray(r.get("bias", np.zeros(6)), np.float64)
        ok = bool(np.asarray(r.get("pim_valid", False)))
        self.imu.append((r["pim"], int(r["pim_key_j"])) if ok else None)
        self._disps[k] = np.asarray(r["disps"], np.float32) / s
        self._conf[k] = np.asarray(r["conf"], np.float16)
        self._images[k] = np.asarray(r["images"], np.uint8)
        self.keys.append(key)
        self.index[key] = k
        if features is not None:
            self.features.append(features)
            if self._bow.shape[0] < self._T.shape[0]:  # first entry, or the store grew
                bow = np.zeros((self._T.shape[0], features.bow.shape[0]), np.float32)
                if self._bow.size:
                    bow[: self._bow.shape[0]] = self._bow
                self._bow = bow
            self._bow[k] = features.bow
        valid = np.atleast_1d(np.asarray(r["rel_valid"]))
        for k in np.flatnonzero(valid):
            T_ij, cov = _scaled(np.asarray(r["rel_T"], np.float64).reshape(-1, 7)[k],
                                np.asarray(r["rel_cov"], np.float64).reshape(-1, 6, 6)[k], s)
            self.factors.append(RelFactor(key, int(np.atleast_1d(r["rel_key_j"])[k]), T_ij, cov,
                                          int(np.atleast_1d(r["rel_m"])[k])))

    def sync(self, world) -> None:
        """The frontend's world changed to ``world`` (a gauge): move every entry with it."""
        s, R, t = G.relative_correction(world, self.world)
        if abs(s - 1.0) < 1e-12 and np.allclose(R, np.eye(3), atol=1e-12) and np.allclose(t, 0.0, atol=1e-12):
            self.world = world
            return
        n = len(self)
        for k in range(n):
            self._T[k] = G.correct_pose(self._T[k], s, R, t)
        self._v[:n] = s * self._v[:n] @ R.T
        self._scale_map(s)
        self.world = world

    def _scale_map(self, s: float) -> None:
        """The scale-dependent parts besides the poses: depth maps (inverse, ÷ s) and the
        relative-pose factors' translations and covariances."""
        self._disps[: len(self)] /= s
        for f in self.factors:
            f.T_ij, f.cov = _scaled(f.T_ij, f.cov, s)

    def set_poses(self, T: np.ndarray) -> None:
        self._T[: len(self)] = T

    def move_entries(self, start: int, R: np.ndarray, t: np.ndarray) -> None:
        """A rigid correction (x ↦ R x + t) of the entries from ``start`` on: poses and velocities."""
        n = len(self)
        for k in range(start, n):
            self._T[k] = G.correct_pose(self._T[k], 1.0, R, t)
        self._v[start:n] = self._v[start:n] @ R.T

    def rescale(self, s: float, center: np.ndarray) -> None:
        """Every entry's map scaled by ``s`` about ``center`` (x ↦ center + s (x − center)):
        positions, depth maps (inverse, ÷ s) and the relative-pose factors' translations (and
        covariances); velocities and biases are metric already and stay; the loops' pixel
        targets do not depend on the scale. Used once, after the final optimisation estimated
        the metric scale (``BackendConfig.final_scale``)."""
        n = len(self)
        self._T[:n, 4:] = center + s * (self._T[:n, 4:] - center)
        self._scale_map(s)

    def set_motion(self, v: np.ndarray, bias: np.ndarray) -> None:
        self._v[: len(self)] = v
        self._bias[: len(self)] = bias

    def imu_links(self) -> list[tuple[int, int, object]]:
        """(i, j, Preintegrated) of every stored keyframe whose IMU interval reaches the next
        stored keyframe (the backend's IMU factors; store indices)."""
        out = []
        for i, m in enumerate(self.imu):
            if m is not None and m[1] in self.index:
                out.append((i, self.index[m[1]], m[0]))
        return out

    def set_world(self, world) -> None:
        self.world = world
