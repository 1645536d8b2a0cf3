"""``bamf train-eval --plot``: the held-out flow-error picture (``train.figures``)."""

from __future__ import annotations

import numpy as np

from bamf_jax.cli import main


def test_flow_error_picture_of_a_held_out_clip(tiny_cfg, tmp_path):
    """The per-pixel end-point errors (numpy, from the unroll's final poses and upsampled depths
    reprojected beside the ground truth) average to the unroll's own EPE metric
    (``losses.flow_loss``), and the picture draws the first flow edge with its error."""
    from bamf_jax.train import heldout_clips
    from bamf_jax.train.figures import clip_flow_error, plot_flow_error
    from bamf_jax.train.loop import init_params

    clip = heldout_clips(tiny_cfg, 1)[0]
    fe = clip_flow_error(init_params("random", 0), tiny_cfg, clip)
    n_edges = 2 * (tiny_cfg.n_frames - 1) * tiny_cfg.cameras  # adjacent frames, both ways, each camera
    H, W = tiny_cfg.size[1], tiny_cfg.size[0]
    assert fe["epe"].shape == (n_edges, H, W) and fe["flow_gt"].shape == (n_edges, H, W, 2)
    ok = np.isfinite(fe["epe"])
    assert 0.5 < ok.mean() <= 1.0 and (fe["epe"][ok] >= 0).all()
    np.testing.assert_allclose(np.nanmean(fe["epe"]), fe["metric_epe"], rtol=1e-4)
    drawn = plot_flow_error(tmp_path / "flow.png", fe)
    assert (tmp_path / "flow.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert drawn["edge"] == (0, 1, 0) and abs(drawn["mean_epe_all"] - fe["metric_epe"]) < 1e-3 * fe["metric_epe"] + 1e-6
    assert drawn["valid_fraction"] == ok[0].mean()


def test_the_picture_never_replaces_the_params(tmp_path, capsys):
    params = tmp_path / "params.msgpack"
    params.write_bytes(b"not read")
    assert main(["train-eval", str(params), "--plot", str(params)]) == 2
    err = capsys.readouterr().err
    assert "--plot" in err and "is the input PARAMS" in err and params.read_bytes() == b"not read"


def test_train_eval_says_what_it_runs(capsys):
    """``bamf train-eval`` renders its clips and compiles the unroll (minutes at the defaults on
    a 2-core CPU): a line says so at once, then the elapsed time, then the metrics."""
    from bamf_jax.cli import main

    assert main(["train-eval", "random", "--frames", "3", "--iters", "1", "--clips", "1"]) == 0
    cap = capsys.readouterr()
    assert "bamf train-eval: 1 held-out clip(s)" in cap.err and "done in" in cap.err, cap.err
    assert "EPE" in cap.out and "pose error" in cap.out, cap.out
