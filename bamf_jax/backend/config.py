"""Settings of the loop-closing backend (``--mode slam`` / ``--mode vo-slam``)."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class BackendConfig:
    """Loop search, loop verification and semi-pose-graph BA (BAMF-SLAM §Semi-Pose-Graph BA).

    Thresholds in feature-grid pixels are for a 512 px wide image and scale with the processing
    width (like the frontend's VO thresholds): the flow of a given viewpoint change in grid
    pixels is proportional to the width."""

    loop_thresh: float = 22.0
    """Loop candidates: mean bidirectional induced flow (grid px at 512 px wide) of depth camera 0
    between the newest retired keyframe and a stored one, under the current estimates, below
    this. DROID's ``backend_thresh`` (22, droid_spec §e.6): the paper's relaxed frame distance."""
    min_valid: float = 0.5
    """A candidate's induced flow counts only when this fraction of the grid reprojects inside
    the other lens (DROID: 0.75)."""
    min_gap: int = 0
    """Keyframes between a candidate and the newest one, at least; 0: the frontend's buffer
    (every keyframe that shared the window is excluded)."""
    max_candidates: int = 2
    """Candidates verified per new keyframe (lowest induced flow first)."""
    nms: int = 3
    """Skip a candidate (a, b) within ``nms`` keyframes of an accepted loop in both indices."""
    min_confident: float = 0.5
    """Verification 1: fraction of the grid (inside the lens, every depth camera) with loop-edge
    confidence > 0.5. Measured against the truth on Hilti exp06 (4 cameras, 140 s; ``benchmarks/
    bench_pgo_replay.py``): the error of a loop's relative pose correlates with a low fraction
    (−0.51); at 0.3 the 146 accepted loops had a median error of 1.4 cm, worse than the odometry
    chain between their keyframes (1.1 cm), and took the final keyframe ATE from 2.72 (without
    loops) to 2.92 cm; keeping the 39 loops at ≥ 0.5 gives 2.73 cm in a replay. In the full run at
    0.5 the 43 accepted loops' median error is 0.55 cm (the chain's 0.76 cm), but the frame ATE
    stayed 3.04 cm (3.03 at 0.3): on that trajectory the VIO drift is as small as a loop's error.
    On the TUM-VI rig every accepted loop was above 0.5 (median 0.77): room1 120 s is unchanged."""
    max_residual_px: float = 0.5
    """Verification 2 (grid px, not scaled: the flow's accuracy is a fraction of a full-resolution
    pixel at any width): median reprojection residual of the confident pixels after the loop's
    relative pose is refined from its own edges."""
    gate_prob: float = 0.999
    """Verification 3: χ² gate (6 DoF) on the loop's relative pose against the graph's."""
    gate_cov_scale: float = 100.0
    """Inflation of the graph's and the loop's covariances in the gate: σ̂²H⁻¹ holds the depths
    fixed and is overconfident for drift (see the backend docs for the measured d² values)."""
    gate_drift_trans: float = 0.02
    """VO: the χ² gate also allows a drift of the graph's relative pose that grows linearly with
    the chain's path length L: standard deviation ``gate_drift_trans · L`` per translation axis
    (``loops.drift_covariance``), added to the κ-inflated covariances. VO drifts systematically
    (heading and scale), which the chain of per-factor covariances, a sum of independent errors,
    does not describe: on TUM-VI room2 (60 s, 128², DIS; the tune half of the issue-28 suite)
    the right loops (refined relative pose within 3° and 10 cm of the truth) differed from the
    graph's relative pose by up to 0.99 m and 37° over chains of up to 48 m, and the κ gate alone
    rejected 751 of them, so VO-SLAM stayed at 0.98× VO. Set from those labels (room2 and room3,
    seed 1, 1269 right loops at the gate): 0.02 m/m and 0.005 rad/m are the smallest values of
    the grid {0.01, 0.02, 0.03, 0.05} × {0.001, 0.002, 0.005, 0.01} at which every one of them
    passes; in the twin rooms none is accepted still, nor on the 60 s corridor walk
    (``benchmarks/logs/issue28/``). 0: off. Not in VIO, whose IMU observes scale, roll and pitch."""
    gate_drift_rot: float = 0.005
    """VO: the same for the rotation (rad per metre of the chain)."""
    factor_cov_scale: float = 1.0
    """Calibration of the dense-flow factors in the semi-pose-graph BA (relative-pose factors,
    loops as relative poses, loop reprojection edges): their covariance σ̂²H⁻¹ is multiplied by
    this. σ̂²H⁻¹ treats every pixel of the dense flow as an independent measurement; against
    ground truth (``benchmarks/bench_factor_nees.py``) the frontend's factors have a mean NEES
    of 701 (TUM-VI rig, 256², m ≈ 7200 residuals) and about 1010 (Hilti 4 cameras, 256×192,
    m ≈ 8000) where 6 is calibrated, i.e. they are 117–169× overconfident. Scaling every vision
    factor alike moves no optimum in VO; in VIO it changes their weight against the IMU factors
    and the roll/pitch prior. Measured with 100 (RESULTS.md, bench_slam "factor calibration"):
    the 8 s demo 0.41 → 0.37 cm, but Hilti exp06 140 s 3.28 → 3.39 cm ("gaps") and 3.16 → 3.22 cm
    ("all"): the IMU factors the backend holds are consistent with the truth (χ² 10–36 per
    15-dim factor) but not with the frontend's estimate (up to 230), whose own balance of vision
    and IMU is the uncalibrated one, so the default stays the paper's 1 until the frontend is
    calibrated the same way."""
    every: int = 25
    """Semi-pose-graph BA every this many retired keyframes (besides after each accepted loop);
    0: only after loops and at the end."""
    min_interval: int = 10
    """Keyframes between two backend BAs at least (loops found meanwhile wait for the next one):
    the BA's reduced system is dense (6K × 6K), so its cost grows with the store."""
    iters: int = 4
    """Gauss-Newton iterations of a backend call."""
    linear_solver: str = "pcg"
    """The BA's reduced system: "pcg" (conjugate gradients on the factor blocks, linear in the
    keyframes per iteration) or "cholesky" (dense, exact, cubic)."""
    final_iters: int = 8
    """Gauss-Newton iterations of the final global optimisation."""
    loop_edge_capacity: int = 32
    """Loop reprojection edges in one BA (the newest loops); older loops enter as relative pose
    factors (their refined T_ab and covariance), so a call stays bounded."""
    retrieval: bool = True
    """Appearance retrieval (ORB bag of words, :mod:`bamf_jax.backend.retrieval`) for the keyframes
    whose frame-distance search found no loop: it sees revisits after drift the current estimates
    cannot (the candidate's pose comes from PnP on ORB matches, then the same dense verification)."""
    retrieval_min_score: float = 0.3
    """Appearance candidates: DBoW2's normalised score η = s(b, a) / s(b, b−1) (the score with the
    previous keyframe, the best a revisit can look) at least this."""
    retrieval_candidates: int = 2
    """Appearance candidates verified per keyframe (highest score first; 2, because a repeated
    place scores as high as the true one and only the verification tells them apart)."""
    pnp_min_inliers: int = 15
    """The appearance candidate's PnP (RANSAC on ORB matches) needs this many inliers."""
    vocabulary: str | None = None
    """The ORB vocabulary file; None: the one shipped with the package (trained on synthetic
    images, ``python -m bamf_jax.backend.retrieval``)."""
    imu_factors: str = "gaps"
    """VIO: which IMU preintegration factors between consecutive stored keyframes enter the
    semi-pose-graph BA: "all" (velocities and biases free); "gaps" (default: only on links the
    frontend left without a relative-pose factor, a camera blackout, so the graph stays one
    piece; velocities and biases held at the frontend's); "none". Measured: "all" moves the
    estimate away from the frontend's (8 s demo 0.40 → 0.69 cm ATE; 0.49 cm with
    ``factor_cov_scale`` 100): the IMU factors are calibrated (χ² at the ground truth median 18
    per 15-dim factor) but the frontend's estimate, vision-dominated, violates them (median 57),
    so taking them all re-balances a good estimate (``benchmarks/bench_factor_nees.py --imu``)."""
    final_scale: bool = True
    """VIO: the final global optimisation also estimates the map's metric scale: IMU factors on
    every link between stored keyframes (velocities and biases free), one free global scale
    ``s`` that enters only them (``s · (p_j − p_i)``), and no roll/pitch prior (the IMU factors
    observe gravity). The relative-pose factors keep the map's shape; the IMU of the whole run
    sets its size, as ORB-SLAM3's full inertial BA refines the scale. Then the store, the
    window's keyframes included, is scaled by ``s`` about the oldest keyframe. Why: on the
    Hilti rig DIS biases the map's scale (40 s, 4 cameras, 256×192: VO 1.1% small, VIO 0.28%;
    exact correspondences: 0.01%), and on exp06 140 s two thirds of the SE3 ATE is that scale
    (keyframe ATE 2.99 cm, 0.96 cm after a Sim3 alignment), which loops cannot correct. Replays of
    the final BA (``benchmarks/bench_pgo_replay.py``): Hilti 3.00 → 1.55 cm (s = 1.0022),
    room1 30 s 1.42 → 1.30 cm (s = 0.995). The final call then ignores ``imu_factors`` (which
    still sets the calls during the run)."""
    final_scale_max_sigma: float = 0.0005
    """The final scale is applied only if its marginal standard deviation (``ba.marginal_variance``
    at the solution) is at most this; otherwise the final optimisation runs again with the scale
    held, as the calls during the run. σ comes from factors whose covariances are overconfident
    (the Hilti estimate 1.0023 is 0.16% from the scale the truth needs, about 12 σ), so it
    measures observability, not the error. Measured (estimate, σ, effect on the frame ATE):
    Hilti exp06 140 s 1.0023, 0.00013, 3.1 → 1.6 cm; room1 120 s 0.9994, 0.00013; figure-eight
    120 s 0.9951, 0.00032, 0.80 → 0.49 cm (the truth needed 0.9950); the 8 s demo 1.0056,
    0.0009, 0.40 → 0.53 cm (wrong: 4 s of IMU after the initialisation), hence the bound; the
    60 s corridor walk, nearly constant velocity, σ 0.021 (the estimate ran to 0.23)."""
    imu_bridge_sigmas: tuple[float, float, float] = (0.1, 0.05, 0.005)
    """VIO: (velocity m/s, accelerometer bias m/s², gyroscope bias rad/s) standard deviations of
    the state behind an IMU-predicted chain link in the χ² gate, where the frontend left no
    relative-pose factor (a camera blackout: ``loops.imu_relative_pose``)."""
    gravity_information: float = 1e8
    """VIO: information (rad⁻²) of the prior holding each keyframe's roll and pitch (gravity is
    observable; a loop corrects yaw and position, as in a 4-DoF pose graph)."""

    def __post_init__(self):
        for name in ("loop_thresh", "max_residual_px", "gate_cov_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"BackendConfig.{name}={getattr(self, name)!r} must be > 0")
        if not 0 < self.gate_prob < 1:
            raise ValueError(f"BackendConfig.gate_prob={self.gate_prob!r} must be in (0, 1)")
        if not 0 <= self.min_confident <= 1 or not 0 < self.min_valid <= 1:
            raise ValueError("BackendConfig: min_confident and min_valid are fractions in [0, 1]")
        if self.imu_factors not in ("all", "gaps", "none"):
            raise ValueError(f"BackendConfig.imu_factors={self.imu_factors!r} must be 'all', 'gaps' or 'none'")
        if self.linear_solver not in ("pcg", "cholesky"):
            raise ValueError(f"BackendConfig.linear_solver={self.linear_solver!r} must be 'pcg' or 'cholesky'")
        if not (self.gate_drift_trans >= 0 and self.gate_drift_rot >= 0):
            raise ValueError(f"BackendConfig.gate_drift_trans/rot={self.gate_drift_trans!r}/{self.gate_drift_rot!r} "
                             "must be >= 0")
        if not self.final_scale_max_sigma > 0:
            raise ValueError(f"BackendConfig.final_scale_max_sigma={self.final_scale_max_sigma!r} must be > 0")
        if not self.factor_cov_scale > 0:
            raise ValueError(f"BackendConfig.factor_cov_scale={self.factor_cov_scale!r} must be > 0")
        for name in ("min_gap", "nms", "every", "min_interval"):
            if getattr(self, name) < 0:
                raise ValueError(f"BackendConfig.{name}={getattr(self, name)!r} must be >= 0")
        if not 0 <= self.retrieval_min_score <= 1:
            raise ValueError(f"BackendConfig.retrieval_min_score={self.retrieval_min_score!r} must be in [0, 1]")
        if self.vocabulary is not None:
            from pathlib import Path

            if not Path(self.vocabulary).is_file():
                raise ValueError(f"BackendConfig.vocabulary={self.vocabulary!r}: file not found")
        for name in ("max_candidates", "iters", "final_iters", "loop_edge_capacity", "retrieval_candidates",
                     "pnp_min_inliers"):
            if getattr(self, name) < 1:
                raise ValueError(f"BackendConfig.{name}={getattr(self, name)!r} must be >= 1")

    def loop_thresh_at(self, width: int) -> float:
        """``loop_thresh`` in grid px at the processing ``width``."""
        return self.loop_thresh * width / 512.0
