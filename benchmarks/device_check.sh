#!/usr/bin/env bash
# One prepared device check: every figure a GPU (or TPU) is wanted for, in one run of at most
# 8 minutes with no network (issue 25, item 4). From the repository root:
#
#   bash benchmarks/device_check.sh --out DIR      # on the device; DIR defaults to $OUT, else out/device_check
#   bash benchmarks/device_check.sh --dry-run --out DIR    # the same cases, tiny, on any CPU (CI runs it)
#   bash benchmarks/device_check.sh --list-fields  # the fields every JSON row has, per kind, and the cases
#
# Options: --no-install (skip the offline install; --dry-run implies it), --total-s S (the whole
# run's wall-time limit, default 480), --only PREFIX (only the cases whose name starts with it),
# --jobs N (cases compiling at once; default half the cores, at most 8; the dry run: 1).
# $PYTHON picks the interpreter (default python3: the machine's own, with its JAX and Flax).
#
# What it does, in order:
#   1. prints the devices JAX sees and nvidia-smi's card name; without --dry-run it stops unless
#      JAX sees a GPU or TPU (one line on stderr, exit 2);
#   2. (not with --dry-run / --no-install) installs, offline, what the machine lacks: each module
#      below that does not import is installed from the wheels in .whl/ (git-ignored), then the
#      project itself (pip install --no-deps -e .; with no setuptools there, PYTHONPATH alone);
#   3. runs benchmarks/_device_check.py (its docstring and CASES: the cases, sizes, durations):
#      one process per job (a step case, one B of a run_batch case, the training step), up to
#      --jobs of them compiling at once, one at a time on the device; one JSON line per job in
#      DIR/device_check.jsonl (a job that did not fit, failed or ran out of time has its row too,
#      with its status); console output also in DIR/device_check.log, each process's stderr in
#      DIR/logs/, the package list in DIR/pip_freeze.txt.
#
# The time plan (a fresh machine, an empty compilation cache; an estimate from the CPU until a
# device run replaces it). Compilation dominates: 21 programs (4 step programs at the paper's
# sizes, 16 run_batch programs: B is a static shape, the training step with its 15 unrolled
# iterations). On the 2-core development VM one chunk program takes 95-185 s to trace, lower and
# compile at the dry run's sizes (about 20 s of it tracing); assumed on the device's host (faster
# cores, XLA's parallel GPU code generation) 60-90 s each, so 8 jobs compiling at once get
# through them in about 3 waves (~4 min). Each job's measured run is capped (measure_s: 45 s;
# training 90 s) and follows a warm-up of two chunks; estimated at 5-20 s for a step case (8 s of
# frames: 160 at 20 Hz, chunks of 16, so 9 chunks after the first for the keyframe /
# non-keyframe fit), 3-45 s per run_batch B (1.2 s of frames: 24, chunks of 8; the keyframe
# scheduler runs a keyframe's work only for the lanes that need it), ~40 s for the training
# step (6 clips rendered, the network initialised, 1 warm-up + 5 timed steps); about 4 min one
# after the other, overlapping the compile waves. With ~30 s of start-up: about 6-7 min of the 8. The
# jobs start in CASES order, so when the estimate is wrong the last run_batch cases are the
# ones skipped (a job starts only while its min_s fits in what is left; at the deadline every
# job still running is killed and recorded as a timeout).
#
# The wheels for a CUDA JAX image (JAX 0.11.x, Flax and its dependencies preinstalled, Python
# 3.12). Download them on a machine with network, from the repository root (pure-Python wheels
# are py3-none-any, and match these flags too):
#
#   python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#     --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
#     -d .whl equinox==0.13.8 jaxtyping==0.3.11 wadler-lindig==0.1.8 lineax==0.1.1 optimistix==0.1.0 \
#     jaxlie==1.5.0 jax-dataclasses==1.6.3 opencv-python-headless==5.1.0.95 optax==0.2.9 absl-py==2.5.1 \
#     msgpack==1.2.4 pyyaml==6.0.5 typing-extensions==4.16.0
#
# (the versions this project's venv runs; the last five normally come with Flax and are only
# installed where they do not import). Checked 2026-12-20: all 13 download, 63.0 MiB together,
# 60.8 MiB of it opencv (skip it where cv2 already imports). The figures go to
# benchmarks/RESULTS.md with the card's name.
#
# The dry run on the 2-core development VM (CI runs it after the tests): 1.6 min with a warm
# compilation cache (load ~2 from other jobs); 5.7 min with its four run_batch programs to
# compile (60-70 s each at load ~2); 46 min with an empty cache at load 4-11 (before the keyframe
# scheduler: nine programs to compile, 95-430 s each).
set -euo pipefail
# (all in one function: bash has read the whole script before it runs a line of it)
main() {
local self
self="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/$(basename "${BASH_SOURCE[0]}")"
cd "$(dirname "$self")/.."
PY=${PYTHON:-python3}
dry=0 install=1 total=480 out=${OUT:-} pass=() only=()
while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) dry=1; install=0 ;;
    --no-install) install=0 ;;
    --out) out=$2; shift ;;
    --out=*) out=${1#--out=} ;;
    --total-s) total=$2; shift ;;
    --only) only+=(--only "$2"); shift ;;
    --jobs) pass+=(--jobs "$2"); shift ;;
    --list-fields) exec "$PY" benchmarks/_device_check.py --list-fields ;;
    -h|--help) sed -n '2,/^set -euo/p' "$self" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    *) echo "device_check.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done
out=${out:-out/device_check}
mkdir -p "$out"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
exec > >(tee -a "$out/device_check.log") 2>&1

# 1. what this machine is
XLA_PYTHON_CLIENT_PREALLOCATE=false "$PY" - "$dry" <<'PY'
import sys
try:
    import jax
except ImportError as e:
    sys.exit(f"device_check: JAX does not import ({e}): the check runs on the machine's own JAX")
devs = jax.devices()
print(f"JAX {jax.__version__}, {len(devs)} device(s): {devs} ({devs[0].device_kind})")
if sys.argv[1] != "1" and devs[0].platform not in ("gpu", "tpu"):
    print(f"device_check: JAX sees no GPU or TPU (platform {devs[0].platform}); the full check needs one (--dry-run runs on the CPU)",
          file=sys.stderr)
    sys.exit(2)
PY
if command -v nvidia-smi >/dev/null; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
else
  echo "nvidia-smi: not present"
fi

# 2. offline install of what is missing
if [ "$install" = 1 ]; then
  # module:distribution, for everything the check imports that a JAX + Flax image may lack
  need="equinox:equinox jaxtyping:jaxtyping wadler_lindig:wadler-lindig lineax:lineax optimistix:optimistix
        jaxlie:jaxlie jax_dataclasses:jax-dataclasses cv2:opencv-python-headless optax:optax absl:absl-py
        msgpack:msgpack yaml:pyyaml typing_extensions:typing-extensions"
  missing=$("$PY" - $need <<'PY'
import importlib.util, sys
print(" ".join(d for m, d in (a.split(":") for a in sys.argv[1:]) if importlib.util.find_spec(m) is None))
PY
)
  export PIP_BREAK_SYSTEM_PACKAGES=1 PIP_DISABLE_PIP_VERSION_CHECK=1
  if [ -n "$missing" ]; then
    echo "missing: $missing"
    [ -d .whl ] || { echo "device_check: $missing do not import and there is no .whl/ folder (see this script's header)" >&2; exit 1; }
    "$PY" -m pip install --no-index --no-deps --find-links .whl $missing \
      || { echo "device_check: installing $missing from .whl/ failed (see this script's header)" >&2; exit 1; }
  fi
  if "$PY" -c "import setuptools" 2>/dev/null; then
    "$PY" -m pip install --no-index --no-deps --no-build-isolation -e . >/dev/null \
      || echo "pip install -e . failed: the check runs from PYTHONPATH=$PWD"
  else
    echo "no setuptools here: the check runs from PYTHONPATH=$PWD (not installed)"
  fi
fi
"$PY" -c "import bamf_jax.slam, bamf_jax.train, cv2" \
  || { echo "device_check: bamf_jax does not import (above); install what is missing" >&2; exit 1; }
"$PY" -m pip list --format=freeze >"$out/pip_freeze.txt" 2>/dev/null || true

# 3. the cases, within what is left of the total
deadline=$((total - SECONDS - 10))
[ "$dry" = 1 ] && pass+=(--dry-run) || pass+=(--deadline-s "$deadline")
rc=0
"$PY" benchmarks/_device_check.py --out "$out" ${pass[@]+"${pass[@]}"} ${only[@]+"${only[@]}"} || rc=$?
"$PY" benchmarks/_device_check.py --check "$out/device_check.jsonl" ${only[@]+"${only[@]}"} || rc=1
echo "device_check: ${SECONDS} s in all; rows in $out/device_check.jsonl"
exit "$rc"
}
main "$@"
