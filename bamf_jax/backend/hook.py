"""The backend as the run loop's hook: ``attach(cfg)`` is what ``bamf run --mode slam`` passes to ``slam.run``.

``BackendHook`` builds a ``Backend`` for one sequence from the run's model and rig, hands it
every retired keyframe (``on_retired``), and after the last frame runs the final global
optimisation and writes its poses, depth maps and metric scale into the run's records
(``finish``), so the trajectory filler, the keyframes and the map carry the loop corrections.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from bamf_jax.backend.backend import Backend
from bamf_jax.backend.config import BackendConfig
from bamf_jax.io import Sequence
from bamf_jax.slam.build import Prepared
from bamf_jax.slam.model import SlamModel
from bamf_jax.slam.records import Records


class BackendHook:
    """One sequence's loop-closing backend (``slam.run.Hook``)."""

    def __init__(self, cfg: BackendConfig, model: SlamModel, prep: Prepared, params: dict, flow: str):
        self.backend = Backend(cfg, prep.rig, model.dims.C, prep.cfg.stride, model.dims.N, inertial=model.vio,
                               gravity=model.cfg.gravity, provider=flow, params=params)

    def on_retired(self, record: dict, state):
        return self.backend.on_retired(record, state)

    def finish(self, rec: Records, state) -> None:
        """The final global optimisation over every keyframe; its poses (and depth maps)
        replace the gauge-corrected records (the store is already in the final world)."""
        bk = self.backend
        n_win = int(jax.device_get(state.n))
        bk.finish(rec.retired[len(rec.retired) - n_win:], state)
        P = bk.poses()
        for rr in rec.retired:
            k = int(rr["key"])
            if k in P:
                rr["T_w_b"] = P[k]
                rr["disps"] = np.asarray(bk.store.disps[bk.store.index[k]])
        rec.poses.update(P)
        if bk.scale != 1.0:  # the final optimisation rescaled the map (BackendConfig.final_scale):
            rec.scale_frames(bk.scale)  # the frames' poses relative to their keyframes scale with it

    def stats(self) -> dict:
        return self.backend.stats()

    def loops(self, seq: Sequence) -> list[dict]:
        """The accepted loops, each with its keyframes' stamps (``loops.txt``)."""
        return [{**row, "t_a_ns": int(seq.frame_ts_ns[row["key_a"]]), "t_b_ns": int(seq.frame_ts_ns[row["key_b"]])}
                for row in self.backend.loop_rows()]

    def candidates(self, seq: Sequence) -> list[dict]:
        """Every verified loop candidate (``Backend.candidate_rows``) with its keyframes' stamps."""
        return [{**row, "t_a_ns": int(seq.frame_ts_ns[row["key_a"]]), "t_b_ns": int(seq.frame_ts_ns[row["key_b"]])}
                for row in self.backend.candidate_rows()]


def attach(cfg: BackendConfig | None):
    """The hook factory for ``slam.run(..., hook=attach(cfg))``; None (odometry) for None."""
    return None if cfg is None else functools.partial(BackendHook, cfg)
