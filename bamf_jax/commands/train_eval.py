"""``bamf train-eval PARAMS``: held-out flow EPE and pose error of a params file on unseen synthetic clips."""

from __future__ import annotations

import argparse
import json
import sys

HELP = "Held-out flow EPE and pose error of RFT params on synthetic clips never used in training"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("params", help="params file (`bamf train` OUT/params.msgpack or `bamf convert`), or 'random'")
    parser.add_argument("--config", help="a run's config.json (default: OUT/config.json next to PARAMS, if any)")
    parser.add_argument("--size", help="image size WxH (default: the run's, else 128x128)")
    parser.add_argument("--rig", help="rig preset or camchain yaml (default: the run's, else tumvi)")
    parser.add_argument("--frames", type=int, help="frames per clip (default: the run's, else 7)")
    parser.add_argument("--iters", type=int, help="update + BA iterations (default: the run's, else 15)")
    parser.add_argument("--clips", type=int, default=8, help="held-out clips (default 8)")
    parser.add_argument("--seed", type=int, default=0, help="held-out seed stream (never a training stream)")
    parser.add_argument("--batch", type=int, default=2, help="clips per evaluation call")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--plot", metavar="PNG", help="write the flow-error picture of the first held-out clip "
                                                      "(its source image, true flow, end-point error, histogram)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bamf_jax.commands._common import parse_size

    try:
        from bamf_jax.train import TrainConfig

        cfg_path = Path(args.config) if args.config else Path(args.params).parent / "config.json"
        cfg = TrainConfig.load(cfg_path) if cfg_path.is_file() else TrainConfig()
        kw = {"batch": args.batch, "cache_dir": None}
        if args.size:
            kw["size"] = parse_size(args.size)
        if args.rig:
            kw["rig"] = args.rig
        if args.frames:
            kw["n_frames"] = args.frames
        if args.iters:
            kw["iters"] = args.iters
        cfg = cfg.replace(**kw)
        if args.clips < 1:
            raise ValueError(f"--clips {args.clips}: must be >= 1")
        if args.plot:
            from bamf_jax.io._atomic import check_not_input

            check_not_input(args.plot, (("PARAMS", None if args.params == "random" else args.params),
                                        ("--config", cfg_path if cfg_path.is_file() else None)), option="--plot")
        from bamf_jax.commands._common import enable_compilation_cache
        from bamf_jax.train.loop import init_params

        enable_compilation_cache()
        params = init_params(args.params, cfg.seed) if args.params == "random" else init_params(args.params, 0)
    except ValueError as e:
        print(f"bamf train-eval: error: {e}", file=sys.stderr)
        return 2
    from bamf_jax.slam.report import Progress
    from bamf_jax.train import evaluate, heldout_clips

    # Never silent: rendering the clips and the unroll's first compile take minutes on a 2-core CPU.
    with Progress(1).busy(f"bamf train-eval: {args.clips} held-out clip(s), the unroll compiled on its first run "
                          "for this configuration (cached afterwards)"):
        clips = heldout_clips(cfg, args.clips, seed=args.seed)
        res = evaluate(params, cfg, clips)
    m = res["mean"]
    if args.plot:
        from bamf_jax.train.figures import clip_flow_error, plot_flow_error

        drawn = plot_flow_error(args.plot, clip_flow_error(params, cfg, clips[0]),
                                title=f"{args.params}: held-out {clips[0].source}")
        res["plot"] = {"path": str(args.plot), **drawn}
    if args.json:
        print(json.dumps({"params": args.params, "config": json.loads(cfg.to_json()), **res}, indent=1))
        return 0
    print(f"{args.params}: {len(clips)} held-out clips ({cfg.rig}, {cfg.size[0]}x{cfg.size[1]}, {cfg.n_frames} frames, "
          f"{cfg.iters} iterations)")
    print(f"  EPE            {m['epe']:.3f} px   (adjacent frames, full resolution, last iteration)")
    print(f"  pose error     |tau| {m['t_err']:.4f} (normalised units), rotation {m['r_err_deg']:.3f} deg (graph edges)")
    print(f"  loss           {m['loss']:.4f} (geo {m['geo']:.4f}, res {m['res']:.4f}, flow {m['flow']:.4f})")
    for c, r in zip(clips, res["clips"]):
        print(f"    {c.source:<48} EPE {r['epe']:.3f} px, |tau| {r['t_err']:.4f}, rot {r['r_err_deg']:.3f} deg")
    if args.plot:
        print(f"  flow-error picture of {clips[0].source}: {args.plot}")
    return 0
