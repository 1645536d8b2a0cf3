"""The backend inside a run: a short synthetic VO sequence (the TUM-VI rig circling in room1's
first seconds), the tiny frontend of tests/slam/test_pipeline.py, loops by frame distance."""

from __future__ import annotations

import numpy as np
import pytest

import bamf_jax.slam
from bamf_jax.backend import BackendConfig, attach
from bamf_jax.commands.run import backend_config, frontend_mode
from bamf_jax.eval import ate
from bamf_jax.io import read_tum
from tests.slam.test_pipeline import tiny_cfg


@pytest.fixture(scope="module")
def syn():
    from bamf_jax.sim import SimConfig, synthesize

    s = synthesize(SimConfig.demo(duration_s=3.0, size=(128, 128)))
    s.render_all()
    return s


@pytest.fixture(scope="module")
def runs(syn):
    cfg = tiny_cfg("vo")
    odo = bamf_jax.slam.run(syn.to_sequence(), cfg, flow="oracle", progress=False)
    slam = bamf_jax.slam.run(syn.to_sequence(), cfg, flow="oracle", progress=False, hook=attach(BackendConfig(every=4)))
    return odo, slam


def test_slam_run_closes_loops_and_reports_them(runs, syn, tmp_path):
    odo, slam = runs
    b = slam.stats["backend"]
    assert odo.stats["backend"] is None and odo.loops is None
    assert b["keyframes_stored"] == slam.stats["keyframes"]  # retired + the final window
    assert b["loops_accepted"] == len(slam.loops) >= 1
    assert b["loops_accepted"] + sum(b["loops_rejected"].values()) == b["loop_candidates"]
    assert b["ba_calls"] >= 2 and b["ba_calls_detail"][-1]["kind"] == "final"
    assert all(c["status"] == 0 and c["cost_after"] <= c["cost_before"] * (1 + 1e-3) for c in b["ba_calls_detail"])
    assert set(b["timing_s"]) == {"loop_search", "retrieval", "loop_edges", "verification", "semi_pose_graph_ba",
                                  "final_ba"}
    for lp in slam.loops:  # loops join keyframes more than the buffer apart, with confident flow
        ia, ib = (int(np.searchsorted(syn.frame_ts_ns, lp[k])) for k in ("t_a_ns", "t_b_ns"))
        assert syn.frame_ts_ns[ia] == lp["t_a_ns"] and ib > ia
        assert lp["correspondences"] > 0 and lp["median_residual_px"] <= BackendConfig().max_residual_px
    # One pose per frame; the backend's poses are those of the keyframes written
    assert len(slam.trajectory) == len(odo.trajectory) == len(syn.frame_ts_ns)
    # SLAM is not worse than odometry on this sequence (exact correspondences: both are close)
    e_odo = ate(odo.keyframes, syn.frame_ground_truth).stats.rmse
    e_slam = ate(slam.keyframes, syn.frame_ground_truth).stats.rmse
    assert e_slam < max(1.5 * e_odo, 0.01), (e_slam, e_odo)
    paths = bamf_jax.io.write_outputs(slam, tmp_path)
    rows = [ln.split() for ln in paths["loops.txt"].read_text().splitlines() if not ln.startswith("#")]
    assert len(rows) == len(slam.loops) and all(r[-2] in ("frame_distance", "appearance") for r in rows)
    assert len(read_tum(paths["trajectory.txt"])) == len(syn.frame_ts_ns)
    assert "loops.txt" not in bamf_jax.io.write_outputs(odo, tmp_path / "odo")


def test_every_candidate_is_logged_and_the_accepted_ones_match_the_truth(runs, syn):
    """``RunResult.loop_candidates`` (issue 28's loop labels): one row per verified candidate,
    outcomes that add up to the backend's counts, the accepted ones the loops; labelled from the
    simulator's exact poses (``bench_slam.label_candidates``), every accepted loop's refined
    relative pose is within the correctness bounds (exact correspondences here)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    from bench_slam import label_candidates

    _, slam = runs
    b, cands = slam.stats["backend"], slam.loop_candidates
    assert len(cands) == b["loop_candidates"]
    outcomes = [c["outcome"] for c in cands]
    assert outcomes.count("accepted") == b["loops_accepted"]
    assert {o: outcomes.count(o) for o in set(outcomes) - {"accepted"}} == b["loops_rejected"]
    acc = [(c["key_a"], c["key_b"]) for c in cands if c["outcome"] == "accepted"]
    assert acc == [(lp["key_a"], lp["key_b"]) for lp in slam.loops]
    assert all(c["T_ab"] is not None for c in cands if c["outcome"] in ("accepted", "residual", "chi2_gate"))
    assert all(c["d2_uninflated"] is not None for c in cands if c["outcome"] in ("accepted", "chi2_gate"))
    d2 = [c["d2_uninflated"] for c in cands if c["d2_uninflated"] is not None]  # the gate's own summary
    assert len(d2) == b["gate_d2_uninflated"]["n"] and np.isclose(np.median(d2), b["gate_d2_uninflated"]["median"])
    lab = label_candidates(cands, syn, 1.0)
    assert lab["accepted"] == len(slam.loops) and lab["precision"] == 1.0, lab
    assert all(r["true_loop"] for r in lab["rows"] if r["outcome"] == "accepted")


def test_slam_result_does_not_depend_on_the_chunk(runs, syn):
    """The backend acts on each retired keyframe right after the frame that retired it (the
    scan halts there), so the chunk size only changes how many frames a device call holds:
    chunks of 4 and 64 give the loops, keyframes and poses of the chunk-16 run."""
    _, ref = runs
    assert ref.stats["chunk"] == 16 and len(ref.loops) >= 1
    e_ref = ate(ref.keyframes, syn.frame_ground_truth).stats.rmse
    for chunk in (4, 64):
        res = bamf_jax.slam.run(syn.to_sequence(), tiny_cfg("vo"), flow="oracle", progress=False, chunk=chunk,
                                hook=attach(BackendConfig(every=4)))
        assert [(lp["key_a"], lp["key_b"]) for lp in res.loops] == [(lp["key_a"], lp["key_b"]) for lp in ref.loops]
        assert res.stats["backend"]["ba_calls"] == ref.stats["backend"]["ba_calls"]
        np.testing.assert_array_equal(res.keyframes.ts_ns, ref.keyframes.ts_ns)
        np.testing.assert_allclose(res.keyframes.wxyz_xyz, ref.keyframes.wxyz_xyz, atol=1e-5)
        np.testing.assert_allclose(res.trajectory.wxyz_xyz, ref.trajectory.wxyz_xyz, atol=1e-5)
        e = ate(res.keyframes, syn.frame_ground_truth).stats.rmse
        assert abs(e - e_ref) <= 1e-5 * max(e_ref, 1e-3), (chunk, e, e_ref)
        # one device call per retirement at least: the scan halted at each
        assert res.stats["device_calls"] >= ref.stats["events"].get("keyframes_retired", 0)


def test_cli_modes():
    assert frontend_mode("slam") == "vio" and frontend_mode("vo-slam") == "vo" and frontend_mode("vio") == "vio"
    assert backend_config("vio") is None and isinstance(backend_config("slam"), BackendConfig)
    with pytest.raises(ValueError, match="gate_prob"):
        BackendConfig(gate_prob=1.5)


def test_no_loop_on_a_walk_without_revisits():
    """A one-way corridor walk (pillars repeat along it): whatever the two detectors propose,
    no loop is accepted."""
    from bamf_jax.sim import SimConfig, synthesize

    syn = synthesize(SimConfig(motion="oneway", duration_s=6.0, size=(128, 128), seed=3))
    gt = syn.frame_ground_truth.wxyz_xyz[:, 4:]
    assert np.ptp(gt[:, 0]) > 4.0 and np.all(np.diff(gt[:, 0]) > 0)  # it only moves on
    res = bamf_jax.slam.run(syn.to_sequence(), tiny_cfg("vo"), flow="oracle", progress=False,
                            hook=attach(BackendConfig(every=4)))
    b = res.stats["backend"]
    assert b["keyframes_stored"] >= 12
    assert b["loop_candidates_by_detector"]["appearance"] > 0  # the pillars look alike: proposals come
    assert b["loops_accepted"] == 0 and res.loops == []
    assert sum(b["loops_rejected"].values()) == b["loop_candidates"]
