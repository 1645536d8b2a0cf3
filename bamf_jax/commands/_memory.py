"""Memory a command will need, against what the machine has: checked before any work, so that
an image size too large for the machine is one line at once instead of a process swapping or
killed by the kernel minutes later (``bamf synth --size 10000x10000`` grew to 9.9 GB RSS).

No JAX at import.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

# Peak RSS of `bamf synth` at 64x64 (nothing scales with the image there): the interpreter, JAX
# and XLA's compiled render, the world, the trajectory and the IMU. Measured 385 MB on the 2-core
# development machine; rounded up.
SYNTH_BASE_BYTES = 400 * 2**20


@dataclass(frozen=True)
class Estimate:
    """``total`` bytes = ``base`` + ``cameras`` × ``pixels`` (of one image) × ``per_pixel`` bytes."""

    total: int
    base: int
    cameras: int
    pixels: int
    per_pixel: int


def synth_bytes_per_pixel(supersample: int = 1, realistic: bool = False) -> int:
    """Bytes that ``bamf synth`` holds per camera pixel (``bamf_jax.sim.sequence``, rendered on
    the fly, ``render=False``), from the buffers it keeps; s = ``supersample``:

    * the rig's rays (``sim.render.rig_rays``): float32 bearings and a bool mask per sub-ray,
      13·s², and the same at the pixel centres, 13 (a separate array even for s = 1);
    * two frames in flight (``iter_frames`` dispatches frame k+1 while frame k is converted):
      each the range and the box index of every sub-ray (float32, int32: 8·s²), for s > 1 the
      centre rays' range and index (8), and the uint8 image (1);
    * the shading temporaries of one frame: the texture value and the face index per sub-ray
      (float32, int32: 8·s²);
    * the host copy being written: the uint8 image and the float32 range map (5), and the PNG
      encoder's output (about 1);
    * realistic photometry (``sim.photometric``): the vignetting map (4), and per frame in
      flight the radiance sum, its mean, the vignetted radiance, the noisy DN, its noise draw
      and the masked DN (6 float32: 24) and about three motion-blur sub-frame renders in flight
      (radiance, range, box index: 3 × 12): 2 × 60 + 4 = 124.

    At s = 1, ideal: 58 B per pixel. Checked against the peak RSS (``/usr/bin/time -v``) of
    0.2 s TUM-VI runs: 2048x2048 estimated 872 MB, measured 865 MB; 1024x1024 ``--supersample
    2`` 773 vs 801 MB; 1024x1024 ``--photometric realistic`` 767 vs 765 MB. Rendering does
    not hold the sequence's frames: their number does not matter."""
    s2 = int(supersample) ** 2
    rays = 13 * s2 + 13
    in_flight = 2 * (8 * s2 + (8 if supersample > 1 else 0) + 1)
    shade = 8 * s2
    host = 5 + 1
    photo = 124 if realistic else 0
    return rays + in_flight + shade + host + photo


def synth_estimate(num_cameras: int, size: tuple[int, int], supersample: int = 1,
                   realistic: bool = False) -> Estimate:
    """Peak memory of ``bamf synth`` for ``num_cameras`` cameras of ``size`` (width, height)."""
    per = synth_bytes_per_pixel(supersample, realistic)
    pixels = int(size[0]) * int(size[1])
    return Estimate(SYNTH_BASE_BYTES + int(num_cameras) * pixels * per, SYNTH_BASE_BYTES, int(num_cameras), pixels, per)


def available_bytes() -> tuple[int, str] | None:
    """Memory available to a new allocation now, and where the number comes from:
    ``MemAvailable`` of /proc/meminfo (Linux: free memory plus reclaimable caches), else the
    free physical pages (``os.sysconf``); None when neither can be read."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024, "MemAvailable in /proc/meminfo"
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "free physical memory (os.sysconf)"
    except (ValueError, OSError, AttributeError):
        return None


def gb(n: int) -> str:
    return f"{n / 1e9:.1f} GB" if n >= 1e9 else f"{n / 1e6:.0f} MB"


def check_fits(est: Estimate, option: str, value: str) -> None:
    """Raise ValueError naming ``option value``, the estimate and what the machine has when
    ``est.total`` exceeds the available memory (:func:`available_bytes`; nothing is refused
    when that is unknown)."""
    have = available_bytes()
    if have is None:
        return
    n, source = have
    if est.total > n:
        raise ValueError(f"{option} {value}: would need about {gb(est.total)} of memory ({est.cameras} camera(s) x "
                         f"{est.pixels:,} px x {est.per_pixel} B + {gb(est.base)}), but this machine has {gb(n)} "
                         f"available ({source}); choose a smaller size")


# --- memory mappings -------------------------------------------------------------------------
# XLA's CPU backend loads every compiled kernel as its own object with about three memory
# mappings (code, read-only data, data): a large program needs tens of thousands. The default
# training step (7 frames, 15 unrolled iterations, 24 edges, 128x128) peaked at 27.5k mappings
# while compiling on the 2-core development machine (benchmarks/bench_train_default.py). Linux
# caps a process at vm.max_map_count (65530 by default); past it mmap fails inside XLA, which
# ends in a segmentation fault, not an error.
MAP_COUNT_LIMIT_FILE = "/proc/sys/vm/max_map_count"


def map_count() -> int | None:
    """Memory mappings of this process now (``/proc/self/maps`` lines); None off Linux."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def map_limit() -> int | None:
    try:
        with open(MAP_COUNT_LIMIT_FILE) as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


class MapWatch:
    """Polled while a large program compiles (``check()``, cheap enough each second): once the
    process holds more than ``fraction`` of ``vm.max_map_count`` mappings, ``check`` returns the
    one-line explanation to print before ending the process with an error, instead of the
    segmentation fault XLA gives when the limit is reached; None while there is room."""

    def __init__(self, fraction: float = 0.92, limit: int | None = None):
        self.limit = map_limit() if limit is None else limit
        self.fraction = fraction
        self.peak = 0

    def check(self, count: int | None = None) -> str | None:
        n = map_count() if count is None else count
        if n is None or not self.limit:
            return None
        self.peak = max(self.peak, n)
        if n <= self.fraction * self.limit:
            return None
        return (f"the compile holds {n} memory mappings of the {self.limit} that vm.max_map_count allows; "
                "XLA crashes (segmentation fault) when they run out. Raise the limit (sudo sysctl -w "
                "vm.max_map_count=262144) or compile a smaller program (fewer --iters, --frames or --edges)")
