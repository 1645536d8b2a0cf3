"""``bamf train OUT``: train the RFT network through bundle adjustment on synthetic multi-fisheye clips."""

from __future__ import annotations

import argparse
import sys

HELP = "Train the RFT network through differentiable BA on synthetic multi-fisheye clips"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", help="run folder: checkpoint.msgpack, params.msgpack, metrics.{jsonl,csv}, loss_curves.png")
    parser.add_argument("--steps", type=int, default=1000, help="total optimiser steps (the one-cycle schedule's length)")
    parser.add_argument("--batch", type=int, default=1, help="clips per step (vmapped; sharded over local devices)")
    parser.add_argument("--size", default="128x128", metavar="WxH", help="image size, multiples of 8, >= 128x128")
    parser.add_argument("--rig", default="tumvi", help="rig preset (tumvi, hilti2022, hilti2022_4cam) or camchain yaml")
    parser.add_argument("--cameras", type=int, default=1, help="rig cameras per clip (2+ adds cross-camera edges)")
    parser.add_argument("--frames", type=int, default=7, help="frames per clip (DROID: 7)")
    parser.add_argument("--iters", type=int, default=15, help="update + BA iterations per unroll (DROID: 15)")
    parser.add_argument("--edges", type=int, help="edge capacity per clip (default: what DROID's graph can use)")
    parser.add_argument("--init", default="random", help="'random' or a params file (`bamf convert` / `bamf train`)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the random init and the training clips")
    parser.add_argument("--lr", type=float, default=2.5e-4, help="peak learning rate (DROID: 2.5e-4)")
    parser.add_argument("--checkpoint-every", type=int, default=50, help="steps between checkpoints")
    parser.add_argument("--eval-every", type=int, default=0, help="held-out evaluation every N steps (0: never)")
    parser.add_argument("--eval-clips", type=int, default=4, help="held-out clips per evaluation")
    parser.add_argument("--max-minutes", type=float, help="stop (with a checkpoint) after this much wall time")
    parser.add_argument("--cache", help="cache rendered clips in this folder")
    parser.add_argument("--resume", action="store_true", help="continue the run in OUT up to --steps")
    parser.add_argument("--overwrite", action="store_true",
                        help="OUT may hold files (another run's): they are removed before training starts")
    parser.add_argument("--no-progress", action="store_true", help="no progress line")


def config_from_args(args):
    from bamf_jax.commands._common import parse_size
    from bamf_jax.train import TrainConfig

    size = parse_size(args.size)
    kw = dict(rig=args.rig, size=size, cameras=args.cameras, n_frames=args.frames, iters=args.iters,
              edge_capacity=args.edges, seed=args.seed, lr=args.lr, steps=args.steps, batch=args.batch,
              checkpoint_every=args.checkpoint_every, cache_dir=args.cache)
    return TrainConfig(**kw)


def check_run_folder(out, *, resume: bool, overwrite: bool, protect: tuple = ()) -> None:
    """OUT, checked before any work: not a file, in a writable place, not an input nor holding
    or inside one (``protect``), and empty unless the run resumes (then it holds a checkpoint,
    checked by the caller) or ``overwrite`` (the caller then removes another run's files, once
    every other check has passed)."""
    from bamf_jax.io._atomic import check_output_dir

    check_output_dir(out, overwrite=overwrite or resume, option="OUT", protect=protect)


def input_paths(args) -> tuple[tuple[str, str], ...]:
    """The run's inputs (no output may touch them): the --init params file (not read on
    --resume), the clip cache, a camchain given as --rig."""
    from pathlib import Path

    items = [("--cache", args.cache), ("--rig", args.rig if Path(args.rig).is_file() else None)]
    if not args.resume and args.init != "random":
        items.append(("--init", args.init))
    return tuple((k, p) for k, p in items if p)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    try:
        cfg = config_from_args(args)
        ckpt_path = Path(args.out) / "checkpoint.msgpack"
        if args.init != "random" and not Path(args.init).is_file():
            raise ValueError(f"--init {args.init!r}: not 'random' and not a params file")
        if args.resume and not ckpt_path.is_file():
            raise ValueError(f"--resume: {args.out} has no checkpoint.msgpack")
        check_run_folder(Path(args.out), resume=args.resume, overwrite=args.overwrite, protect=input_paths(args))
        if args.resume:
            from bamf_jax.train.checkpoint import read_checkpoint

            # Kind, fields, config, params' structure and finiteness, before any work; the run's
            # own settings then, of which only the length (and checkpoint interval) may change.
            saved, _, _, _ = read_checkpoint(ckpt_path)
            cfg = saved.replace(steps=args.steps, checkpoint_every=args.checkpoint_every, cache_dir=args.cache)
        elif args.init != "random":
            from bamf_jax.rft.params import check_params_file

            check_params_file(args.init, "--init")  # as `bamf run --weights`: structure, finite
        from bamf_jax.train.data import training_rig

        training_rig(cfg)  # validates the rig and camera count before any work
        if args.overwrite and not args.resume and Path(args.out).is_dir():
            import shutil

            shutil.rmtree(args.out)
    except ValueError as e:
        print(f"bamf train: error: {e}", file=sys.stderr)
        return 2
    import os

    from bamf_jax.commands._common import StopFlag, enable_compilation_cache
    from bamf_jax.commands._memory import MapWatch
    from bamf_jax.io._atomic import remove_on_abort
    from bamf_jax.train import train

    enable_compilation_cache()
    out = Path(args.out)
    # A new run's OUT holds nothing of value until its first checkpoint (it was absent, empty,
    # or cleared by --overwrite): a stop or an abort before then leaves it as it was.
    fresh, created = not args.resume, not out.exists()
    print(f"training {cfg.n_frames}-frame clips of {cfg.cameras} camera(s) of {cfg.rig} at {cfg.size[0]}x{cfg.size[1]}, "
          f"batch {cfg.batch}, {cfg.iters} iterations, {cfg.edges} edge slots, {cfg.steps} steps -> {args.out}",
          file=sys.stderr)
    resume_hint = f"resume with `bamf train {args.out} --resume --steps {cfg.steps}`"
    with StopFlag("bamf train", after="this step (a compile in progress finishes first)",
                  then="saving its checkpoint",
                  kept=("the checkpoint in OUT is unchanged" if not fresh else "nothing of this run was kept"
                        if created else f"{out} holds only this run's config.json")) as stop:

        def kept(step):  # a checkpoint is on disk: OUT is a result now, and an abort keeps it
            remove_on_abort(out, remove=False)
            stop.kept = f"the checkpoint of step {step} in {out} is kept; {resume_hint}"

        watch = MapWatch()

        def maps_left():  # XLA segfaults when vm.max_map_count runs out: an error line instead
            msg = watch.check()
            if msg is None:
                return
            print(f"\nbamf train: error: {msg}; {stop.kept}", file=sys.stderr, flush=True)
            if fresh and not (out / "checkpoint.msgpack").exists():
                _clear_new_run(out, created)
            os._exit(1)  # the step's thread is inside XLA: nothing can unwind it

        if created:
            out.mkdir(parents=True)
            remove_on_abort(out)
        try:
            res = train(args.out, cfg, init=args.init, resume=args.resume, progress=not args.no_progress,
                        eval_every=args.eval_every, eval_clips=args.eval_clips, max_minutes=args.max_minutes,
                        stop=stop, on_checkpoint=kept, while_waiting=maps_left)
        except ValueError as e:
            print(f"bamf train: error: {e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:  # a signal outside the flag's reach (not the main thread)
            print(f"bamf train: interrupted; {resume_hint} ...", file=sys.stderr)
            return 130
        finally:
            if fresh and not (out / "checkpoint.msgpack").exists():
                _clear_new_run(out, created)
        if res["stopped"]:
            sig = "SIGINT" if stop.exit_code == 130 else "SIGTERM"
            if (out / "checkpoint.msgpack").exists() and res["step"] > 0:
                print(f"bamf train: {sig}: stopped at step {res['step']} of {cfg.steps}; kept the checkpoint of "
                      f"step {res['step']} in {out}; {resume_hint}", file=sys.stderr)
            elif fresh:
                print(f"bamf train: {sig}: stopped before the first step ended; nothing was kept"
                      f"{f' ({out} removed)' if created else ''}", file=sys.stderr)
            else:
                print(f"bamf train: {sig}: stopped before a step ended; the checkpoint in {out} is unchanged",
                      file=sys.stderr)
            return stop.exit_code
    m = res["metrics"]
    print(f"step {res['step']} in {res['seconds']:.0f} s: " + ", ".join(f"{k} {v:.4g}" for k, v in sorted(m.items())))
    print(f"  params      {Path(args.out) / 'params.msgpack'}  (bamf run --flow rft --weights ...)")
    print(f"  checkpoint  {Path(args.out) / 'checkpoint.msgpack'}")
    print(f"  curves      {Path(args.out) / 'loss_curves.png'}")
    return 0


def _clear_new_run(out, created: bool) -> None:
    """A new run stopped or failed before its first checkpoint: remove what it wrote (OUT itself
    if this command made it, else OUT's entries: it was empty, or cleared by --overwrite)."""
    import shutil

    from bamf_jax.io._atomic import remove_on_abort

    remove_on_abort(out, remove=False)
    if created:
        shutil.rmtree(out, ignore_errors=True)
        return
    for p in out.iterdir():
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() and not p.is_symlink() else p.unlink(missing_ok=True)
