"""The functional core as a program: one compile per model, no host transfers inside the scan,
``vmap`` across sequences (and sharded over devices), ``jax.grad`` through a run, monocular VIO.

References: single runs for the batch (the same program unbatched), central finite differences
for the gradient (float64), the simulator's exact ground truth for the monocular run.
Compile time dominates: the tiny sequence and configuration of ``test_pipeline`` (same
compiled programs where possible)."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import bamf_jax.slam
from bamf_jax.eval import ate
from bamf_jax.slam import report
from bamf_jax.slam.inputs import FrameSource
from bamf_jax.slam.run import chunk_program
from tests.slam.test_pipeline import SIZE, tiny_cfg


@pytest.fixture(scope="module")
def syn():
    from bamf_jax.sim import SimConfig, synthesize

    s = synthesize(SimConfig.demo(duration_s=3.0, size=SIZE))
    s.render_all()
    return s


def _dropped(seq, frames):
    from bamf_jax.io.types import Sequence

    idx = np.flatnonzero(~np.isin(np.arange(len(seq)), frames))
    return Sequence(name=f"{seq.name}-dropped", calibration=seq.calibration, frame_ts_ns=seq.frame_ts_ns[idx], imu=seq.imu,
                    load_images=lambda k: seq.images(int(idx[k])), ground_truth=seq.ground_truth,
                    load_depth=lambda k: seq.depth(int(idx[k])), root="")


def test_no_recompilation_after_the_first_chunk(syn, caplog, monkeypatch):
    """A VIO run through the IMU initialisation, culling, retirement and a dropped frame
    compiles its step once: nothing compiles after the first chunk."""
    seq = _dropped(syn.to_sequence(), [30])
    marks = []

    def progress(self, done, keyframes):
        marks.append(len(caplog.records))

    monkeypatch.setattr(report.Progress, "__call__", progress)
    with jax.log_compiles(True), caplog.at_level(logging.DEBUG):
        res = bamf_jax.slam.run(seq, tiny_cfg("vio"), flow="oracle", progress=True, chunk=16)
    ev = res.stats["events"]
    assert ev.get("imu_init_ok") == 1 and ev.get("keyframes_culled", 0) >= 1 and ev.get("keyframes_retired", 0) >= 1
    assert len(marks) == 4  # 60 frames in chunks of 16
    later = [r.getMessage()[:100] for r in caplog.records[marks[0]:marks[-1]] if "ompil" in r.getMessage()]
    assert not later, later


def _run_chunk_under_the_transfer_guard(seq, cfg, flow, weights=None):
    from bamf_jax.slam.pipeline import init_state

    model, params, prep = bamf_jax.slam.build(seq, cfg, flow, weights)
    src = FrameSource(seq, model, prep, oracle=flow == "oracle", frames=len(seq))
    frames = src.chunk(0, 16)
    state = init_state(model, params, jax.tree.map(lambda x: x[0], frames))
    state, model_d, params_d, frames_d = jax.device_put((state, model, params, frames))
    chunk_program(False, False)(model_d, params_d, state, frames_d)  # compile (or cache) outside the guard
    with jax.transfer_guard("disallow"):
        state, outs = chunk_program(False, False)(model_d, params_d, state, frames_d)
        jax.block_until_ready(outs)
    assert int(jax.device_get(state.n)) > 0


def test_no_host_transfer_inside_the_scan(syn):
    """On the oracle path the jitted chunk runs under ``transfer_guard("disallow")``: inputs
    are put on the device explicitly, and nothing crosses inside the scan."""
    _run_chunk_under_the_transfer_guard(syn.to_sequence(), tiny_cfg("vo"), "oracle")


def test_no_host_transfer_inside_the_scan_with_rft(syn, rft_weights):
    """The same on the RFT path (the network inside the step): 128 x 128 (its minimum) and the
    small capacities of ``test_rft_flow``'s smoke run."""
    cfg = tiny_cfg("vo", window=3, edge_capacity=16, imu_init_keyframes=4)
    _run_chunk_under_the_transfer_guard(syn.to_sequence(), cfg, "rft", str(rft_weights))


def test_run_batch_equals_single_runs(syn):
    """Four sequences (different lengths: the shorter ones are padded) at once under vmap:
    each result equals its single run to float32 noise."""
    base = syn.to_sequence()
    seqs = [base, _dropped(base, [10, 11]), _dropped(base, list(range(45, 61))), _dropped(base, [3, 20, 40])]
    cfg = tiny_cfg("vo")
    batch = bamf_jax.slam.run_batch(seqs, cfg, flow="oracle", progress=False)
    for seq, res in zip(seqs, batch):
        one = bamf_jax.slam.run(seq, cfg, flow="oracle", progress=False)
        np.testing.assert_array_equal(res.trajectory.ts_ns, one.trajectory.ts_ns)
        np.testing.assert_array_equal(res.keyframes.ts_ns, one.keyframes.ts_ns)
        np.testing.assert_allclose(res.keyframes.wxyz_xyz, one.keyframes.wxyz_xyz, atol=1e-4)
        a, b = (ate(r.keyframes, syn.frame_ground_truth).stats.rmse for r in (res, one))
        assert abs(a - b) <= 1e-3 * max(b, 1e-5) + 1e-6, (a, b)
    assert batch[0].stats["batch"]["size"] == 4


def test_a_lane_that_waits_for_a_slot_keeps_its_result(syn, caplog, monkeypatch):
    """Two slots (the vmapped slot path) for three sequences and one round a tick: at the first
    frame all three need keyframe work, so one waits with its frame held, and waits again
    later; every result still equals its single run, the scheduler reports the waits, and
    nothing compiles after the first chunk."""
    base = syn.to_sequence()
    seqs = [base, _dropped(base, [10, 11]), base.head(40)]
    cfg = tiny_cfg("vo")
    marks = []
    monkeypatch.setattr(report.Progress, "__call__", lambda self, done, keyframes: marks.append(len(caplog.records)))
    with jax.log_compiles(True), caplog.at_level(logging.DEBUG):
        batch = bamf_jax.slam.run_batch(seqs, cfg, flow="oracle", progress=True, keyframe_slots=2, keyframe_rounds=1)
    later = [r.getMessage()[:100] for r in caplog.records[marks[0]:marks[-1]] if "ompil" in r.getMessage()]
    assert len(marks) >= 4 and not later, later
    monkeypatch.undo()
    b = batch[0].stats["batch"]
    assert b["keyframe_slots"] == 2 and b["keyframe_rounds"] == 1 and sum(b["waiting_ticks"]) >= 1, b
    assert b["keyframes_served"] >= sum(len(r.keyframes.ts_ns) for r in batch), b  # culled ones were served too
    for seq, res in zip(seqs, batch):
        one = bamf_jax.slam.run(seq, cfg, flow="oracle", progress=False)
        np.testing.assert_array_equal(res.trajectory.ts_ns, one.trajectory.ts_ns)
        np.testing.assert_array_equal(res.keyframes.ts_ns, one.keyframes.ts_ns)
        np.testing.assert_allclose(res.keyframes.wxyz_xyz, one.keyframes.wxyz_xyz, atol=1e-4)


SHARDED = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    from bamf_jax.sim import SimConfig, synthesize
    from bamf_jax.slam import run_batch
    sys.path.insert(0, sys.argv[2])
    from tests.slam.test_pipeline import SIZE, tiny_cfg
    s = synthesize(SimConfig.demo(duration_s=1.5, size=SIZE)); s.render_all()
    base = s.to_sequence()
    seqs = [base, base.head(25), base.head(20), base.head(28)]
    cfg = tiny_cfg("vo")
    one = run_batch(seqs, cfg, flow="oracle", progress=False, devices=jax.local_devices()[:1])
    four = run_batch(seqs, cfg, flow="oracle", progress=False)
    b = four[0].stats["batch"]
    print(json.dumps({"devices": len(jax.local_devices()), "sharded": b["devices"], "on": b["state_devices"],
                      "split": b["state_sharded"], "one_split": one[0].stats["batch"]["state_sharded"],
                      "diff": float(max(np.abs(a.keyframes.wxyz_xyz - b.keyframes.wxyz_xyz).max() for a, b in zip(one, four))),
                      "same_ts": all(np.array_equal(a.keyframes.ts_ns, b.keyframes.ts_ns) for a, b in zip(one, four))}))
""")


def test_run_batch_shards_over_four_host_devices(tmp_path):
    """Four emulated CPU devices: the state's lane axis is split over them (asserted on every
    leaf of the final state) and the results equal one device's."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    cache = str(jax.config.jax_compilation_cache_dir or tmp_path)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = subprocess.run([sys.executable, "-c", SHARDED, cache, root], env=env, capture_output=True, text=True, timeout=1500)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["devices"] == 4 and r["sharded"] == 4 and r["on"] == 4 and r["split"] and not r["one_split"], r
    assert r["same_ts"] and r["diff"] < 1e-4, r


GRAD = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    from bamf_jax.config import SlamConfig
    from bamf_jax.sim import SimConfig, synthesize
    import bamf_jax.slam
    from bamf_jax.slam.inputs import FrameSource, pose_at
    from bamf_jax.slam.pipeline import init_state, scan_frames
    s = synthesize(SimConfig.demo(duration_s=1.2, size=(64, 64))); s.render_all()
    seq = s.to_sequence()
    cfg = SlamConfig.tumvi(image_size=(64, 64), mode="vo", window=2, fixed_priors=1, edge_capacity=8,
                           filter_thresh=0.5, keyframe_thresh=0.5, imu_init_keyframes=3, radius=1)
    model, params, prep = bamf_jax.slam.build(seq, cfg, "oracle", provider_kw=dict(noise_px=1.0, seed=3))
    src = FrameSource(seq, model, prep, oracle=True, frames=12)
    frames = src.chunk(0, 12)
    frames = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64) if np.asarray(x).dtype == np.float32 else jnp.asarray(x), frames)
    gt = np.stack([pose_at(seq.ground_truth, int(t)) for t in seq.frame_ts_ns[:12]])
    state0 = init_state(model, params, jax.tree.map(lambda x: x[0], frames))
    def loss(scale):
        p = dict(params, conf_scale=jnp.stack([jnp.ones((), scale.dtype), scale]))
        st, out = scan_frames(model, p, state0, frames)
        keys = jnp.clip(st.key, 0, 11)
        T0 = jnp.asarray(gt)[keys[0]]
        err = (st.T_w_b[:, 4:] - st.T_w_b[:1, 4:]) - (jnp.asarray(gt)[keys, 4:] - T0[4:])
        live = (jnp.arange(st.key.shape[0]) < st.n)[:, None]
        return jnp.sum(jnp.where(live, err, 0.0) ** 2), st.n
    f = jax.jit(lambda x: loss(x)[0])
    x = jnp.asarray(0.7, jnp.float64)
    g = float(jax.jit(jax.grad(lambda x: loss(x)[0]))(x))
    h = 1e-4
    fd = (float(f(x + h)) - float(f(x - h))) / (2 * h)
    print(json.dumps({"grad": g, "fd": fd, "n": int(loss(x)[1]), "loss": float(f(x))}))
""")


def test_grad_of_a_trajectory_loss_matches_finite_differences(tmp_path):
    """d(keyframe position error)/d(confidence scale of camera 1) through a short VO run (the
    oracle with 1 px noise; stereo edges into camera 1 against temporal edges into camera 0),
    float64, against central finite differences."""
    cache = str(jax.config.jax_compilation_cache_dir or tmp_path)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = subprocess.run([sys.executable, "-c", GRAD, cache], env={**os.environ, "JAX_PLATFORMS": "cpu"}, cwd=root,
                         capture_output=True, text=True, timeout=1500)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["n"] >= 2 and np.isfinite(r["grad"]) and r["loss"] > 0
    assert abs(r["grad"]) > 1e-12, r  # the knob matters
    assert abs(r["grad"] - r["fd"]) <= 1e-3 * abs(r["fd"]) + 1e-12, r


def test_monocular_vio_estimates_the_scale(syn):
    """One camera of the TUM-VI rig: no stereo edges, so the vision frame has an arbitrary scale
    and the IMU initialisation must estimate it (``InitConfig.known_scale`` off); the gauge
    function then rescales the whole state. ATE after Sim3 and after SE3 alignment."""
    seq = syn.to_sequence()
    cfg = tiny_cfg("vio", cameras=(0,), camera_roles=None, depth_cameras=(0,), stereo_pairs=(), imu_init_keyframes=5)
    res = bamf_jax.slam.run(seq, cfg, flow="oracle", progress=False)
    s = res.stats
    assert s["imu_initialized"], s["events"]
    assert abs(s["imu_init"]["scale"] - 1.0) > 0.05  # the vision frame was not metric
    sim3 = ate(res.keyframes, syn.frame_ground_truth, align_method="sim3")
    se3 = ate(res.keyframes, syn.frame_ground_truth, align_method="se3")
    assert sim3.stats.rmse < 0.05 and se3.stats.rmse < 0.08, (sim3.stats.rmse, se3.stats.rmse)
    assert abs(sim3.alignment.scale - 1.0) < 0.1  # metric after the initialisation


def test_tracking_program_equals_the_one_padded_to_local_ba(syn):
    """Tracking's own edge capacity (``Dims.E_track``) solves the same problem as padding it to
    the local-BA capacity (the one program both shared before): on a state from a real run, with
    the newest keyframe pushed 1 cm off, poses and depths agree to float32 rounding."""
    import dataclasses

    from bamf_jax.slam import stages

    seq = syn.to_sequence()
    cfg = tiny_cfg("vio")
    res = bamf_jax.slam.run(seq, cfg, flow="oracle", progress=False)
    model, params, _ = bamf_jax.slam.build(seq, cfg, flow="oracle")
    assert model.dims.E_track < model.dims.E
    st = res.state
    st = st.replace(T_w_b=st.T_w_b.at[st.n - 1, 4].add(0.01))
    padded = model.replace(dims=dataclasses.replace(model.dims, E_track=model.dims.E))
    a, sa = jax.jit(lambda s: stages.optimize(model, params, s, True))(st)
    b, sb = jax.jit(lambda s: stages.optimize(padded, params, s, True))(st)
    assert int(sa) == int(sb) == 0
    moved = float(np.abs(np.asarray(a.T_w_b) - np.asarray(st.T_w_b)).max())
    assert moved > 1e-3  # tracking did work
    np.testing.assert_allclose(np.asarray(a.T_w_b), np.asarray(b.T_w_b), atol=1e-5)
    np.testing.assert_allclose(np.asarray(a.disps), np.asarray(b.disps), atol=1e-4)
