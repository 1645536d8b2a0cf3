"""Host-side data model of a visual-inertial sequence (numpy, frozen dataclasses).

Everything here lives on the host: integer nanosecond stamps (``int64``, never float64),
float64 measurements, uint8 images. Readers (:mod:`bamf_jax.io.asl`, :mod:`bamf_jax.io.bag`)
return a :class:`Sequence`; writers take the same pieces. Conversion to JAX arrays (float32,
seconds relative to the sequence start) happens in the SLAM driver, not here.

Frames: the body frame ``b`` is the IMU frame (Kalibr's convention), so ``rig.T_c_b`` is
Kalibr's ``T_cam_imu`` and a :class:`Trajectory` holds ``T_w_b`` = IMU pose in the world.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

if TYPE_CHECKING:  # geometry is a JAX module; keep importing io cheap.
    from bamf_jax.geometry import Rig


def _as_ts(x: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 1:
        raise ValueError(f"{what}: expected shape (N,), got {a.shape}")
    if a.size and a.dtype.kind not in "iu":
        raise ValueError(f"{what}: timestamps must be integer nanoseconds, got dtype {a.dtype}")
    return a.astype(np.int64, copy=False)


def _as_f64(x: np.ndarray, shape_tail: tuple[int, ...], n: int, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (n, *shape_tail):
        raise ValueError(f"{what}: expected shape {(n, *shape_tail)}, got {a.shape}")
    return a


def _freeze(*arrays: np.ndarray | None) -> None:
    for a in arrays:
        if a is not None and a.flags.owndata:
            a.flags.writeable = False


@dataclass(frozen=True)
class ImuData:
    """IMU samples. ``gyro`` (M,3) rad/s, ``accel`` (M,3) m/s² specific force, both in the
    body (= IMU) frame; ``ts_ns`` (M,) int64 strictly increasing (checked by readers)."""

    ts_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    def __post_init__(self) -> None:
        ts = _as_ts(self.ts_ns, "ImuData.ts_ns")
        object.__setattr__(self, "ts_ns", ts)
        object.__setattr__(self, "gyro", _as_f64(self.gyro, (3,), ts.shape[0], "ImuData.gyro"))
        object.__setattr__(self, "accel", _as_f64(self.accel, (3,), ts.shape[0], "ImuData.accel"))

    def __len__(self) -> int:
        return int(self.ts_ns.shape[0])

    def slice(self, i0: int, i1: int) -> ImuData:
        """Samples ``[i0, i1)``."""
        return ImuData(self.ts_ns[i0:i1], self.gyro[i0:i1], self.accel[i0:i1])


@dataclass(frozen=True)
class Trajectory:
    """Poses ``T_w_b`` at ``ts_ns``; ``wxyz_xyz`` (N,7) in jaxlie's layout (unit quaternion
    w,x,y,z then translation). Optional velocity (N,3) m/s in the world frame and IMU biases
    (N,3) (accelerometer m/s², gyroscope rad/s), as in EuRoC's state ground truth."""

    ts_ns: np.ndarray
    wxyz_xyz: np.ndarray
    velocity: np.ndarray | None = None
    bias_acc: np.ndarray | None = None
    bias_gyro: np.ndarray | None = None

    def __post_init__(self) -> None:
        ts = _as_ts(self.ts_ns, "Trajectory.ts_ns")
        n = ts.shape[0]
        object.__setattr__(self, "ts_ns", ts)
        object.__setattr__(self, "wxyz_xyz", _as_f64(self.wxyz_xyz, (7,), n, "Trajectory.wxyz_xyz"))
        for name in ("velocity", "bias_acc", "bias_gyro"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, _as_f64(v, (3,), n, f"Trajectory.{name}"))

    def __len__(self) -> int:
        return int(self.ts_ns.shape[0])

    @property
    def positions(self) -> np.ndarray:
        """(N,3) translation of ``T_w_b``."""
        return self.wxyz_xyz[:, 4:]

    @property
    def quats_wxyz(self) -> np.ndarray:
        """(N,4) rotation of ``T_w_b`` as w,x,y,z."""
        return self.wxyz_xyz[:, :4]

    def subset(self, idx: np.ndarray) -> Trajectory:
        """Rows ``idx`` (an index array or boolean mask)."""
        pick = lambda a: None if a is None else a[idx]  # noqa: E731
        return Trajectory(self.ts_ns[idx], self.wxyz_xyz[idx], pick(self.velocity),
                          pick(self.bias_acc), pick(self.bias_gyro))


@dataclass(frozen=True)
class ImuCalib:
    """IMU noise model with Kalibr's names and units (continuous-time densities):
    gyro noise rad/s/√Hz, accel noise m/s²/√Hz, gyro random walk rad/s²/√Hz,
    accel random walk m/s³/√Hz."""

    rate_hz: float
    gyro_noise_density: float
    accel_noise_density: float
    gyro_random_walk: float
    accel_random_walk: float
    topic: str = "/imu0"


@dataclass(frozen=True)
class Calibration:
    """A camera rig plus IMU noise. ``rig.T_c_b`` is Kalibr's ``T_cam_imu`` (body = IMU).
    ``camera_names`` are Kalibr's keys (``cam0``, ``cam1``, ...); ``topics`` the per-camera
    rostopics when known; ``source`` the file it was read from (for messages)."""

    rig: Rig
    camera_names: tuple[str, ...]
    imu: ImuCalib | None
    topics: tuple[str, ...] = ()
    source: str = ""

    @property
    def num_cameras(self) -> int:
        return len(self.camera_names)

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) shared by every camera of the rig."""
        cam = self.rig.camera(0)
        return int(cam.width), int(cam.height)


@dataclass
class Warnings:
    """Counted warnings of a reader: ``counts[kind]`` and the first few messages per kind.
    Nothing is dropped silently: every skipped frame/sample is counted here."""

    counts: dict[str, int] = field(default_factory=dict)
    messages: list[str] = field(default_factory=list)
    max_messages_per_kind: int = 5

    def add(self, kind: str, message: str) -> None:
        n = self.counts.get(kind, 0)
        self.counts[kind] = n + 1
        if n < self.max_messages_per_kind:
            self.messages.append(f"[{kind}] {message}")

    def __len__(self) -> int:
        return sum(self.counts.values())

    def __iter__(self):
        return iter(self.messages)

    def __bool__(self) -> bool:
        return bool(self.counts)

    def summary(self) -> str:
        return ", ".join(f"{k}: {v}" for k, v in sorted(self.counts.items())) or "no warnings"


class Sequence:
    """A lazily loaded sequence of synchronized multi-camera frames and an IMU stream.

    Attributes: ``name``, ``calibration``, ``frame_ts_ns`` (F,) int64, ``imu`` (:class:`ImuData`),
    ``ground_truth`` (:class:`Trajectory` or None), ``warnings`` (:class:`Warnings`).
    ``images(k)`` → (C,H,W) uint8 in the rig's image size; ``depth(k)`` → (C,H,W) float32 metric
    range along the ray (|p_c|), or None when the sequence has no depth; ``imu_between(k)``.

    Readers construct it with loader callables, so nothing is decoded before it is asked for.
    """

    def __init__(
        self,
        *,
        name: str,
        calibration: Calibration,
        frame_ts_ns: np.ndarray,
        imu: ImuData,
        load_images: Callable[[int], np.ndarray],
        ground_truth: Trajectory | None = None,
        load_depth: Callable[[int], np.ndarray] | None = None,
        warnings: Warnings | None = None,
        root: str = "",
    ) -> None:
        self.name = name
        self.calibration = calibration
        self.frame_ts_ns = _as_ts(frame_ts_ns, "Sequence.frame_ts_ns")
        self.imu = imu
        self.ground_truth = ground_truth
        self.warnings = warnings if warnings is not None else Warnings()
        self.root = root
        self._load_images = load_images
        self._load_depth = load_depth
        _freeze(self.frame_ts_ns)

    def __len__(self) -> int:
        return int(self.frame_ts_ns.shape[0])

    def head(self, n: int) -> Sequence:
        """The first ``n`` frames (the same IMU stream, ground truth and loaders)."""
        if not 1 <= n <= len(self):
            raise ValueError(f"{self.name}: head({n}) of a sequence of {len(self)} frames")
        return Sequence(name=self.name, calibration=self.calibration, frame_ts_ns=self.frame_ts_ns[:n], imu=self.imu,
                        load_images=self._load_images, ground_truth=self.ground_truth, load_depth=self._load_depth,
                        warnings=self.warnings, root=self.root)

    def __repr__(self) -> str:
        return (f"Sequence({self.name!r}, frames={len(self)}, cameras={self.calibration.num_cameras}, "
                f"imu={len(self.imu)}, gt={'yes' if self.ground_truth is not None else 'no'}, "
                f"warnings={self.warnings.summary()})")

    def _check_k(self, k: int) -> int:
        k = int(k)
        if not 0 <= k < len(self):
            raise IndexError(f"frame {k} out of range [0, {len(self)}) in {self.name}")
        return k

    def images(self, k: int) -> np.ndarray:
        """(C,H,W) uint8 images of frame ``k``."""
        return self._load_images(self._check_k(k))

    def depth(self, k: int) -> np.ndarray | None:
        """(C,H,W) float32 range |p_c| in metres of frame ``k`` (0 or inf where undefined), or None."""
        k = self._check_k(k)
        return None if self._load_depth is None else self._load_depth(k)

    @property
    def has_depth(self) -> bool:
        return self._load_depth is not None

    def imu_between(self, k: int) -> ImuData:
        """IMU samples with ``t_{k-1} <= t <= t_k``, plus the last sample before ``t_{k-1}`` and
        the first after ``t_k`` when those exist (for interpolation at the frame stamps).
        For ``k = 0`` the interval is ``[t_0, t_0]``."""
        k = self._check_k(k)
        t1 = self.frame_ts_ns[k]
        t0 = self.frame_ts_ns[k - 1] if k > 0 else t1
        ts = self.imu.ts_ns
        i0 = max(int(np.searchsorted(ts, t0, side="left")) - 1, 0)
        if i0 + 1 < ts.shape[0] and ts[i0 + 1] == t0:
            i0 += 1  # a sample exactly at t_{k-1} brackets it already
        i1 = int(np.searchsorted(ts, t1, side="left"))  # first sample >= t_k
        i1 = min(i1, ts.shape[0] - 1)
        return self.imu.slice(i0, i1 + 1)


def subset_calibration(calib: Calibration, cameras) -> Calibration:
    """The calibration of ``cameras`` (indices, in this order) only."""
    idx = [int(k) for k in cameras]
    for k in idx:
        if not 0 <= k < calib.num_cameras:
            raise ValueError(f"camera {k} is not in the calibration ({calib.source}: {calib.num_cameras} cameras)")
    return Calibration(calib.rig.subset(idx), tuple(calib.camera_names[k] for k in idx), calib.imu,
                       tuple(calib.topics[k] for k in idx) if calib.topics else (), calib.source)


def nearest_stamps(ts: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index into sorted ``ts`` (int64 ns) of the stamp nearest to each ``query`` stamp (ties: earlier)."""
    j = np.clip(np.searchsorted(ts, query), 0, ts.shape[0] - 1)
    jm = np.maximum(j - 1, 0)
    return np.where(np.abs(ts[j] - query) <= np.abs(ts[jm] - query), j, jm)
