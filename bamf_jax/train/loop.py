"""The training driver: data prefetch, steps, metrics files, plots, checkpoints, held-out evaluation.

``train(out, cfg, init=...)`` runs ``cfg.steps`` steps (or resumes a run in ``out`` up to them)
and writes into ``out``:

* ``checkpoint.msgpack`` + ``params.msgpack`` (:mod:`bamf_jax.train.checkpoint`) every
  ``checkpoint_every`` steps, at the end, and on Ctrl-C / SIGTERM (the last finished step);
* ``metrics.jsonl`` and ``metrics.csv``: one row per step (step, wall time, every metric);
  on resume, rows after the checkpoint's step are dropped first, so the files read like one run;
* ``eval.jsonl``: held-out metrics (``evaluate``) every ``eval_every`` steps when asked, and
  ``params_<step>.msgpack`` snapshots at those steps;
* ``loss_curves.png``: the loss terms per step and the held-out EPE / pose error.

Clip ``k`` of step ``s`` is ``sample_clip(cfg, s·batch + k)``: the data of a step depends only on
the seed and the step, so a resumed run sees exactly the clips of an uninterrupted one.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from bamf_jax import rft
from bamf_jax.io._atomic import write_text_atomic
from bamf_jax.train import checkpoint as ckpt
from bamf_jax.train.config import TrainConfig
from bamf_jax.train.data import sample_clip, stack, training_rig
from bamf_jax.train.step import (data_mesh, evaluate_batch, init_opt_state, make_optimizer, make_train_step, replicate,
                                  shard_batch, step_lr)

METRICS_JSONL = "metrics.jsonl"
METRICS_CSV = "metrics.csv"
EVAL_JSONL = "eval.jsonl"
CURVES_PNG = "loss_curves.png"
_COMPATIBLE = ("steps", "checkpoint_every", "cache_dir")  # may change on --resume


def init_params(init: str, seed: int) -> rft.Params:
    """``"random"``: Flax's default init from ``seed``; otherwise a params file (``bamf convert``)."""
    if init == "random":
        return rft.init_params(jax.random.key(seed))
    return rft.load_params(init)


def batch_for_step(cfg: TrainConfig, step: int) -> dict:
    return stack([sample_clip(cfg, step * cfg.batch + k) for k in range(cfg.batch)])


def heldout_clips(cfg: TrainConfig, n: int, seed: int = 0) -> list:
    """``n`` clips of the eval split (other ground-truth files and seed streams than training)."""
    return [sample_clip(cfg, k, seed=seed, split="eval") for k in range(n)]


def evaluate(params, cfg: TrainConfig, clips: list, batch: int | None = None) -> dict:
    """Mean and per-clip held-out metrics of ``params`` on ``clips``."""
    rig = training_rig(cfg)
    batch = batch or cfg.batch
    rows = []
    for s in range(0, len(clips), batch):
        chunk = clips[s : s + batch]
        while len(chunk) < batch:  # keep one compiled batch size
            chunk = chunk + chunk[:1]
        m = evaluate_batch(params, rig, stack(chunk), cfg)
        rows += [{k: float(v[i]) for k, v in m.items()} for i in range(min(batch, len(clips) - s))]
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    return {"mean": mean, "clips": rows}


def _mesh_for(cfg: TrainConfig):
    n = jax.local_device_count()
    if n > 1 and cfg.batch % n == 0:
        return data_mesh()
    return None


_STEP_FNS: dict = {}


COMPILING = "compiling the training step for this configuration (first run only, cached afterwards)"


def _step_fn(cfg: TrainConfig, rig, optimizer, mesh):
    """The jitted step, one per program-relevant config in this process: a resumed or repeated
    ``train`` call in the same process reuses the compiled step instead of compiling (or loading
    from the persistent cache) again."""
    key = (dataclasses.replace(cfg, steps=1, checkpoint_every=1, cache_dir=None), id(rig),
           None if mesh is None else tuple(d.id for d in mesh.devices.flat))
    if key not in _STEP_FNS:
        _STEP_FNS[key] = (rig, make_train_step(cfg, rig, optimizer, mesh))
    return _STEP_FNS[key][1]


def _run_step(step_fn, params, opt_state, batch, lr, first: bool):
    """One optimiser step, its metrics fetched (so the worker, not the main thread, waits for
    the device); the first one says that it compiles, with its elapsed time every 5 s."""
    import contextlib

    from bamf_jax.slam.report import Progress

    with Progress(1).busy(COMPILING) if first else contextlib.nullcontext():
        new_params, new_opt, m = step_fn(params, opt_state, batch, lr)
        m = {k: float(v) for k, v in m.items()}
    return new_params, new_opt, m


def _in_worker(while_waiting, fn, *args, **kw):
    """``fn(*args, **kw)`` on a worker thread, the main thread waiting in Python (and calling
    ``while_waiting()``, if given, about once a second). Why: a signal's Python handler runs
    only on the main thread, between bytecodes; a step called there holds it inside XLA for the
    whole first compile (minutes on a 2-core CPU), so ``bamf train``'s first-signal line came
    only after it, and a second signal could not end the process."""
    import threading

    box: dict = {}

    def target():
        try:
            box["out"] = fn(*args, **kw)
        except BaseException as e:  # re-raised on the caller's thread
            box["err"] = e

    th = threading.Thread(target=target, name="bamf-train-step", daemon=True)
    th.start()
    ticks = 0
    while th.is_alive():
        th.join(0.25)
        ticks += 1
        if while_waiting is not None and ticks % 4 == 0:
            while_waiting()
    if "err" in box:
        raise box["err"]
    return box["out"]


def _truncate_rows(out: Path, step: int) -> None:
    """Drop metric rows after ``step`` (a resumed run rewrites them)."""
    for name in (METRICS_JSONL, EVAL_JSONL):
        p = out / name
        if p.is_file():
            keep = [ln for ln in p.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= step]
            p.write_text("".join(ln + "\n" for ln in keep))
    p = out / METRICS_CSV
    if p.is_file():
        lines = p.read_text().splitlines()
        keep = lines[:1] + [ln for ln in lines[1:] if ln and int(ln.split(",")[0]) <= step]
        p.write_text("".join(ln + "\n" for ln in keep))


def _append(out: Path, row: dict, csv_fields: list[str]) -> None:
    with open(out / METRICS_JSONL, "a") as f:
        f.write(json.dumps(row) + "\n")
    p = out / METRICS_CSV
    new = not p.is_file() or p.stat().st_size == 0
    with open(p, "a") as f:
        if new:
            f.write(",".join(csv_fields) + "\n")
        f.write(",".join(f"{row[k]:.6g}" if isinstance(row[k], float) else str(row[k]) for k in csv_fields) + "\n")


def plot_curves(out: str | Path) -> Path | None:
    """``loss_curves.png`` from ``metrics.jsonl`` (and ``eval.jsonl``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    p = out / METRICS_JSONL
    if not p.is_file():
        return None
    rows = [json.loads(ln) for ln in p.read_text().splitlines() if ln.strip()]
    if not rows:
        return None
    ev = []
    if (out / EVAL_JSONL).is_file():
        ev = [json.loads(ln) for ln in (out / EVAL_JSONL).read_text().splitlines() if ln.strip()]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    st = np.array([r["step"] for r in rows])

    def smooth(y, n=10):
        y = np.asarray(y, float)
        if len(y) < n:
            return y
        c = np.cumsum(np.insert(y, 0, 0.0))
        s = (c[n:] - c[:-n]) / n
        return np.concatenate([y[: n - 1], s])

    for key, label in (("loss", "total"), ("geo", "pose (geodesic) x10"), ("flow", "flow x0.05"), ("res", "residual x0.01")):
        scale = {"loss": 1.0, "geo": 10.0, "flow": 0.05, "res": 0.01}[key]
        axes[0].plot(st, smooth([r[key] * scale for r in rows]), label=label)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].set_title("training loss (weighted terms, 10-step mean)")
    axes[0].legend(fontsize=8)
    axes[1].plot(st, smooth([r["epe"] for r in rows]), label="train EPE (last iteration)")
    if ev:
        axes[1].plot([e["step"] for e in ev], [e["epe"] for e in ev], "o-", label="held-out EPE")
    axes[1].set_xlabel("step")
    axes[1].set_ylabel("px")
    axes[1].set_title("flow end-point error")
    axes[1].legend(fontsize=8)
    axes[2].plot(st, smooth([r["t_err"] for r in rows]), label="train |tau|")
    axes[2].plot(st, smooth([np.radians(r["r_err_deg"]) for r in rows]), label="train |phi| (rad)")
    if ev:
        axes[2].plot([e["step"] for e in ev], [e["t_err"] for e in ev], "o-", label="held-out |tau|")
        axes[2].plot([e["step"] for e in ev], [np.radians(e["r_err_deg"]) for e in ev], "s-", label="held-out |phi|")
    axes[2].set_xlabel("step")
    axes[2].set_title("relative pose error on the graph edges")
    axes[2].legend(fontsize=8)
    fig.tight_layout()
    path = out / CURVES_PNG
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


class _Progress:
    def __init__(self, total: int, start: int, enabled: bool):
        self.total, self.start, self.enabled = total, start, enabled
        self.t0 = time.perf_counter()

    def __call__(self, step: int, m: dict) -> None:
        if not self.enabled:
            return
        done = step - self.start
        dt = time.perf_counter() - self.t0
        w = 24
        n = int(w * step / self.total)
        sys.stderr.write(f"\r[{'#' * n}{'.' * (w - n)}] {step}/{self.total} loss {m['loss']:.3f} geo {m['geo']:.3f} "
                         f"res {m['res']:.3f} flow {m['flow']:.2f} epe {m['epe']:.2f}px {done / max(dt, 1e-9):.3f} steps/s ")
        if step == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def train(out: str | Path, cfg: TrainConfig, *, init: str = "random", resume: bool = False, progress: bool = True,
          eval_every: int = 0, eval_clips: int = 4, stop_after: int | None = None, max_minutes: float | None = None,
          log=None, stop=None, on_checkpoint=None, while_waiting=None) -> dict:
    """Train (or resume) in ``out``; returns ``{"step", "metrics" (last), "seconds", "stopped"}``.

    ``stop_after``: return after this many steps of this call (tests of resuming);
    ``max_minutes``: return (with a checkpoint) once this much wall time has passed;
    ``stop``: a callable polled before every step (``bamf train``'s first-signal flag,
    ``commands._common.StopFlag``): once true, the loop saves the checkpoint of the last step
    that ran and returns with ``stopped`` true (a step in flight, or its first compile, finishes
    first: nothing is raised inside XLA); ``on_checkpoint(step)`` is called after each
    checkpoint is written; ``while_waiting()`` is called about once a second while a step runs
    (``bamf train``'s watch on the process's memory mappings during the compile). A ``KeyboardInterrupt`` (a library caller's Ctrl-C) saves the
    checkpoint and propagates."""
    log = log or (lambda s: print(s, file=sys.stderr))
    stop = stop or (lambda: False)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    optimizer = make_optimizer(cfg)
    start = 0
    if resume:
        saved = ckpt.read_config(out)
        diff = [f.name for f in dataclasses.fields(cfg) if f.name not in _COMPATIBLE
                and getattr(saved, f.name) != getattr(cfg, f.name)]
        if diff:
            raise ValueError(f"{out}: --resume with settings that differ from the checkpoint's: "
                             + ", ".join(f"{k} {getattr(saved, k)!r} -> {getattr(cfg, k)!r}" for k in diff))
        params = init_params("random", cfg.seed)  # structure only
        _, start, params, opt_state = ckpt.load_checkpoint(out, init_opt_state(optimizer, params))
        opt_state = jax.tree.map(lambda x: jax.numpy.asarray(np.asarray(x)), opt_state)
        params = jax.tree.map(np.asarray, params)
        _truncate_rows(out, start)
        log(f"resuming {out} at step {start} of {cfg.steps}")
    else:
        if (out / ckpt.CHECKPOINT).exists():
            raise ValueError(f"{out}: holds a training run already (pass --resume, or choose another OUT)")
        params = init_params(init, cfg.seed)
        opt_state = init_opt_state(optimizer, params)
        for name in (METRICS_JSONL, METRICS_CSV, EVAL_JSONL):
            (out / name).unlink(missing_ok=True)
    write_text_atomic(out / "config.json", json.dumps(dataclasses.asdict(cfg), indent=1, sort_keys=True) + "\n")
    rig = training_rig(cfg)
    mesh = _mesh_for(cfg)
    if mesh is not None:
        log(f"data parallel over {mesh.devices.size} devices")
    params, opt_state = replicate(params, mesh), replicate(opt_state, mesh)
    step_fn = _step_fn(cfg, rig, optimizer, mesh)
    held = heldout_clips(cfg, eval_clips) if eval_every else []
    csv_fields = ["step", "time_s"]
    bar = _Progress(cfg.steps, start, progress)
    last: dict = {}

    def save(step):
        ckpt.save_checkpoint(out, cfg, step, params, opt_state)
        if on_checkpoint is not None:
            on_checkpoint(step)

    pool = concurrent.futures.ThreadPoolExecutor(1)
    step = start
    t_start = time.perf_counter()
    try:
        if eval_every and start == 0:
            _eval_row(out, 0, params, cfg, held, log)
        nxt = pool.submit(batch_for_step, cfg, step) if step < cfg.steps else None
        while step < cfg.steps and not stop():
            batch = nxt.result()
            nxt = pool.submit(batch_for_step, cfg, step + 1) if step + 1 < cfg.steps else None
            new_params, new_opt, m = _in_worker(while_waiting, _run_step, step_fn, params, opt_state,
                                                shard_batch(batch, mesh), step_lr(cfg, step),
                                                first=step == start and progress)
            params, opt_state, step = new_params, new_opt, step + 1
            row = {"step": step, "time_s": round(time.perf_counter() - t_start, 3), **m}
            if len(csv_fields) == 2:
                csv_fields += sorted(m)
            _append(out, row, csv_fields)
            last = m
            bar(step, m)
            if not all(np.isfinite(v) for v in m.values()):
                log(f"\nstep {step}: non-finite metrics {m}; stopping (the last checkpoint is kept)")
                raise FloatingPointError(f"non-finite loss at step {step}")
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                save(step)
            if eval_every and (step % eval_every == 0 or step == cfg.steps) and not stop():
                _eval_row(out, step, params, cfg, held, log)
                plot_curves(out)
            if stop_after is not None and step - start >= stop_after:
                break
            if max_minutes is not None and time.perf_counter() - t_start > 60.0 * max_minutes:
                log(f"\nwall-time budget of {max_minutes} min reached at step {step}")
                break
    except KeyboardInterrupt:
        log(f"\ninterrupted: saving the checkpoint of step {step}")
        save(step)
        plot_curves(out)
        raise
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
    stopped = bool(stop())
    if stopped and step == start:
        # No step ran: nothing new to keep (a fresh run's caller removes what it made).
        return {"step": step, "metrics": last, "seconds": time.perf_counter() - t_start, "stopped": True}
    if stopped:
        log(f"\nstopping: saving the checkpoint of step {step}")
    save(step)
    plot_curves(out)
    return {"step": step, "metrics": last, "seconds": time.perf_counter() - t_start, "stopped": stopped}


def _eval_row(out: Path, step: int, params, cfg: TrainConfig, held: list, log) -> dict:
    r = evaluate(params, cfg, held)["mean"]
    row = {"step": step, **r}
    with open(out / EVAL_JSONL, "a") as f:
        f.write(json.dumps(row) + "\n")
    rft.save_params(params, out / f"params_{step:06d}.msgpack")
    log(f"\nheld-out at step {step}: EPE {r['epe']:.3f} px, |tau| {r['t_err']:.4f}, rot {r['r_err_deg']:.3f} deg")
    return row
