"""``bamf synth OUT``: write a synthetic multi-fisheye visual-inertial sequence with exact ground truth."""

from __future__ import annotations

import argparse

HELP = "Write a synthetic multi-fisheye visual-inertial sequence with exact ground truth"

_RIGS = ("tumvi", "hilti2022", "hilti2022_4cam")
_MOTIONS = ("figure8", "circle", "forward", "oneway", "static")  # = bamf_jax.sim.MOTIONS (no JAX import here)
_WORLDS = ("auto", "room", "corridor", "floor", "stairs")


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size {text!r}: expected WxH, e.g. 256x256") from None
    if w < 8 or h < 8:
        raise argparse.ArgumentTypeError(f"--size {text!r}: width and height must be >= 8")
    return w, h


def _window(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(":"))
    except ValueError:
        vals = ()
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"{what} {text!r}: expected {n} numbers separated by ':'")
    return vals


def check_memory(cfg) -> None:
    """Refuse a size (cameras, supersampling, photometry) whose estimated peak memory
    (``commands._memory.synth_estimate``) exceeds what this machine has available."""
    from bamf_jax.commands._memory import check_fits, synth_estimate
    from bamf_jax.sim.photometric import resolve
    from bamf_jax.sim.rigs import load_rig

    calib = load_rig(cfg.rig)
    size = tuple(cfg.size) if cfg.size is not None else calib.image_size
    realistic = not resolve(cfg.photometric, cfg.rig).is_ideal
    est = synth_estimate(calib.num_cameras, size, cfg.supersample, realistic)
    check_fits(est, "--size" if cfg.size is not None else f"--rig {cfg.rig} at its", f"{size[0]}x{size[1]}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", help="output folder (ASL layout, or sequence.bag + yaml + csv with --bag)")
    parser.add_argument("--rig", default="tumvi",
                        help=f"rig preset ({', '.join(_RIGS)}: calibrations shipped with bamf_jax) or your own "
                             "Kalibr camchain.yaml (default tumvi)")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--trajectory", metavar="GT_FILE",
                     help="follow a real ground-truth file (TUM-VI mocap csv, EuRoC state csv, Hilti/TUM txt)")
    src.add_argument("--motion", choices=_MOTIONS, default="figure8", help="parametric motion (default figure8)")
    parser.add_argument("--offset", type=float, default=0.0, metavar="S",
                        help="start this many seconds into --trajectory (default 0)")
    parser.add_argument("--duration", type=float, default=10.0, metavar="S", help="seconds (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="world, motion and IMU-noise seed (default 0)")
    parser.add_argument("--size", type=_size, metavar="WxH", help="rendered image size (default: the rig's)")
    parser.add_argument("--world", choices=_WORLDS, default="auto", help="scene preset (default auto)")
    parser.add_argument("--camera-rate", type=float, default=20.0, metavar="HZ", help="default 20")
    parser.add_argument("--imu-rate", type=float, default=200.0, metavar="HZ", help="default 200")
    parser.add_argument("--supersample", type=int, default=1, metavar="S", help="S x S rays per pixel (default 1)")
    parser.add_argument("--photometric", choices=("ideal", "realistic", "euroc", "tumvi", "hilti2022"), default="ideal",
                        help="camera photometry: ideal (noise- and blur-free, the default), realistic (the rig's "
                             "preset: motion blur, vignetting, auto exposure, shot/read noise), or a preset name")
    parser.add_argument("--no-imu-noise", action="store_true", help="exact IMU (constant initial biases only)")
    parser.add_argument("--low-texture", action="append", default=[], metavar="SURFACE",
                        help="render a surface nearly textureless (floor, ceiling, wall_x0, ...; repeatable)")
    parser.add_argument("--gain-step", action="append", default=[], metavar="T0:T1:GAIN",
                        help="multiply intensities by GAIN between T0 and T1 seconds (repeatable)")
    parser.add_argument("--block", action="append", default=[], metavar="CAM:T0:T1",
                        help="camera CAM fully obstructed between T0 and T1 seconds (repeatable)")
    parser.add_argument("--bag", action="store_true", help="write a ROS1 bag instead of the ASL folder")
    parser.add_argument("--compressed", action="store_true", help="with --bag: PNG CompressedImage messages")
    parser.add_argument("--no-depth", action="store_true", help="ASL: do not write the ground-truth range maps")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    parser.add_argument("--progress-every", type=int, default=20, metavar="N", help="progress line every N frames")


def run(args: argparse.Namespace) -> int:
    import sys
    import time
    from pathlib import Path

    def fail(msg: str) -> int:
        print(f"bamf synth: error: {msg}", file=sys.stderr)
        return 2

    # 1. validate everything before any work
    from bamf_jax.io._atomic import atomic_dir, check_output_dir

    out = Path(args.out)
    try:
        check_output_dir(out, overwrite=args.overwrite, option="OUT",
                         protect=(("--trajectory", args.trajectory), ("--rig", args.rig if Path(args.rig).exists() else None)))
    except ValueError as e:
        return fail(str(e))
    try:
        gains = tuple(_window(g, 3, "--gain-step") for g in args.gain_step)
        blocks = tuple((int(b[0]), b[1], b[2]) for b in (_window(x, 3, "--block") for x in args.block))
    except argparse.ArgumentTypeError as e:
        return fail(str(e))
    if args.compressed and not args.bag:
        return fail("--compressed needs --bag")
    if args.progress_every < 1:
        return fail(f"--progress-every {args.progress_every}: must be >= 1")

    from bamf_jax.sim.sequence import SimConfig, synthesize, write_sequence

    cfg = SimConfig(rig=args.rig, size=args.size, motion=args.motion, trajectory=args.trajectory,
                    trajectory_offset_s=args.offset, duration_s=args.duration, camera_rate_hz=args.camera_rate,
                    imu_rate_hz=args.imu_rate, seed=args.seed, world=args.world, supersample=args.supersample,
                    imu_noise=not args.no_imu_noise, low_texture=tuple(args.low_texture), gain_steps=gains,
                    blockage=blocks, photometric=args.photometric)
    try:
        cfg.validate()
        check_memory(cfg)  # before the rig's rays are allocated
        seq = synthesize(cfg, render=False)
        for cam, _, _ in blocks:
            if not 0 <= cam < seq.num_cameras:
                return fail(f"--block camera {cam}: the rig has cameras 0..{seq.num_cameras - 1}")
    except ValueError as e:
        return fail(str(e))

    if seq.warnings:
        print(f"bamf synth: warning: reading {cfg.trajectory}: {seq.warnings.summary()}", file=sys.stderr)
        for m in seq.warnings:
            print(f"  {m}", file=sys.stderr)
    W, H = seq.calibration.image_size
    from bamf_jax.commands._common import StopFlag

    # The first signal only sets a flag, polled after each frame (between the renderer's device
    # calls, never inside them); a half-written sequence is worth nothing, so the stop then
    # raises, the temporary folder goes, and `bamf` exits 130/143. A second signal aborts. The
    # flag is up before the header line, so a signal after that line always takes this path.
    stop = StopFlag("bamf synth", then="removing what was written (a partial sequence is not kept)",
                    kept="nothing was written")

    def progress(k: int, n: int) -> None:
        stop.check()
        if k % args.progress_every == 0 or k == n:
            dt = time.perf_counter() - t_start
            print(f"  frame {k}/{n}  {k / max(dt, 1e-9):.1f} frames/s", flush=True)

    try:
        # One set: the sequence and its sim.json appear together, by one rename (write_sequence
        # publishes the sequence first and adds sim.json after).
        with stop:
            print(f"bamf synth: {len(seq)} frames x {seq.num_cameras} cameras at {W}x{H}, {len(seq.imu)} IMU samples, "
                  f"{cfg.duration_s:g} s -> {out}{' (bag)' if args.bag else ''}", flush=True)
            t_start = time.perf_counter()
            with atomic_dir(out, overwrite=args.overwrite) as tmp:
                write_sequence(seq, tmp, bag=args.bag, depth=not args.no_depth, compressed=args.compressed,
                               overwrite=True, progress=progress)
                stop.check()  # a signal during the last frame's write or the metadata
    except ValueError as e:
        return fail(str(e))
    print(f"bamf synth: wrote {out} in {time.perf_counter() - t_start:.1f} s")
    return 0
