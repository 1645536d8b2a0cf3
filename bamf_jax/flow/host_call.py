"""Host stages of the jitted step as named XLA FFI custom calls with Python handlers.

Why not ``jax.pure_callback``: JAX never writes an executable that holds host callbacks to
its persistent compilation cache (``jax/_src/compiler.py``, ``_cache_write``: "Not writing
persistent cache entry ... because it uses host callbacks"), because the callbacks are baked
into the executable (JAX 0.12 lifts this: there the callback path is cached too, tested). So,
on JAX 0.10 and 0.11, the step with the DIS provider was compiled anew in every process:
53 s of a 20 s Hilti run on the 2-core development machine (``benchmarks/RESULTS.md``). A
custom call names its target instead; XLA resolves the name when the executable is built or
loaded, so the program is cached like any other and this process's handler serves it.

The handler implements the XLA FFI C API (``xla/ffi/api/c_api.h``, API versions 0.3 to 0.5,
shipped under ``jax.ffi.include_dir()``) with ``ctypes``: it answers XLA's metadata query, does
nothing in the stages before EXECUTE, and in EXECUTE reads its operands as numpy views of
the device (host) buffers, calls the bound Python function and copies its results into the
result buffers. ctypes takes the GIL for the call; JAX releases it while a program runs.

A target serves several bindings (e.g. two DIS providers with different settings in one
process): the first operand is an ``int32[2]`` key, a stable digest of the binding's settings
(``key_of``), so the same settings give the same program text and the cache entry is shared
across processes. Exceptions cannot travel through XLA: the handler fills float results
with NaN (which the step reports as non-finite flow), keeps the exception, and
``raise_pending()`` re-raises it on the host; the drivers call it after every chunk.

Platforms. The target is registered for ``platform="cpu"`` only (its buffers are host
memory). On any other backend (GPU, TPU) the same bound function runs through
``jax.pure_callback``, which copies the operands to the host and the results back, with the
same dispatch by key and the same exception policy (NaN, kept for ``raise_pending``). The
choice is ``jax.lax.platform_dependent(cpu=custom call, default=callback)``: it is made from
the platforms the program is lowered for, not from the process's default backend, and a
single-platform lowering emits only that platform's branch (``_cond_lowering`` in
``jax/_src/lax/control_flow/conditionals.py`` keeps the branches of the lowering platforms),
so the CPU program holds no host callback and is still written to the persistent cache
(tested). ``BAMF_HOST_CALL=callback`` (read when a program is traced) or the context
manager ``force_callback()`` forces the callback path on every platform, for tests; a jit
cache does not see the mode, so a program traced before keeps its path.

Versions. The structures below were checked against the headers of jaxlib 0.10.2 (FFI API
0.3), 0.11.2 (0.4) and 0.12.1 (0.5): between them only names changed (``Extension_Base``
became ``InternalExtension``, ``ExecutionContext`` ``InvokeContext``), a stage was added
after EXECUTE and functions were appended to the API table; the call frame, buffers,
argument lists, the metadata extension and the data type codes kept their layout. The suite
passed on 0.10.2 and on 0.12.1 (``benchmarks/RESULTS.md``, "A supported JAX range"). A test
asks that the installed header's ``XLA_FFI_API_MAJOR/MINOR`` is one of ``_API_VERSIONS`` and
compares the structure sizes with its ``*_STRUCT_SIZE``; at run time the handler reads the
version XLA passes in the call frame (``XLA_FFI_CallFrame.api->api_version``) and the
``struct_size`` of what it reads, and refuses (the exception policy above) what it was not
checked against. The metadata answer states 0.3, the oldest: the subset these bindings use.
"""

from __future__ import annotations

import contextlib
import contextvars
import ctypes as C
import hashlib
import os
import threading
from collections.abc import Callable, Iterator

import jax
import jax.numpy as jnp
import numpy as np


# --- the C API structures (c_api.h); enums are C ints --------------------------------------
class _ExtBase(C.Structure):
    _fields_ = [("struct_size", C.c_size_t), ("type", C.c_int), ("next", C.c_void_p)]


class _Seq(C.Structure):  # XLA_FFI_Args / XLA_FFI_Rets
    _fields_ = [("struct_size", C.c_size_t), ("ext", C.c_void_p), ("size", C.c_int64),
                ("types", C.POINTER(C.c_int)), ("ptrs", C.POINTER(C.c_void_p))]


class _Attrs(C.Structure):
    _fields_ = [("struct_size", C.c_size_t), ("ext", C.c_void_p), ("size", C.c_int64), ("types", C.c_void_p),
                ("names", C.c_void_p), ("attrs", C.c_void_p)]


class _CallFrame(C.Structure):
    _fields_ = [("struct_size", C.c_size_t), ("ext", C.POINTER(_ExtBase)), ("api", C.c_void_p), ("ctx", C.c_void_p),
                ("stage", C.c_int), ("args", _Seq), ("rets", _Seq), ("attrs", _Attrs), ("future", C.c_void_p)]


class _Buffer(C.Structure):
    _fields_ = [("struct_size", C.c_size_t), ("ext", C.c_void_p), ("dtype", C.c_int), ("data", C.c_void_p),
                ("rank", C.c_int64), ("dims", C.POINTER(C.c_int64))]


class _ApiVersion(C.Structure):
    _fields_ = [("struct_size", C.c_size_t), ("ext", C.c_void_p), ("major", C.c_int), ("minor", C.c_int)]


class _Metadata(C.Structure):
    _fields_ = [("struct_size", C.c_size_t), ("api_version", _ApiVersion), ("traits", C.c_uint32),
                ("state_type_id", C.c_int64)]


class _Api(C.Structure):  # XLA_FFI_Api: its head (the function table after it is not used)
    _fields_ = [("struct_size", C.c_size_t), ("ext", C.c_void_p), ("api_version", _ApiVersion)]


class _MetadataExt(C.Structure):
    _fields_ = [("base", _ExtBase), ("metadata", C.POINTER(_Metadata))]


# XLA_FFI_API_MAJOR / MINOR of the headers these structures were checked against (module doc).
_API_VERSIONS = ((0, 3), (0, 4), (0, 5))
_EXT_METADATA = 1  # XLA_FFI_Extension_Metadata
_STAGE_EXECUTE = 3  # XLA_FFI_ExecutionStage_EXECUTE
_ARG_BUFFER = 1  # XLA_FFI_ArgType_BUFFER / XLA_FFI_RetType_BUFFER
# XLA_FFI_DataType -> numpy (the types the host stages exchange)
_DTYPES = {1: np.bool_, 2: np.int8, 4: np.int32, 5: np.int64, 6: np.uint8, 8: np.uint32, 11: np.float32, 12: np.float64}
# The call frame's size up to and including ``attrs`` (XLA_FFI_CallFrame_STRUCT_SIZE).
_FRAME_SIZE = _CallFrame.future.offset

_HANDLER = C.CFUNCTYPE(C.c_void_p, C.POINTER(_CallFrame))
_targets: dict[str, object] = {}  # name -> the ctypes handler (kept alive here)
_bound: dict[str, dict[tuple[int, int], Callable]] = {}
_locks: dict[str, threading.Lock] = {}
_pending: list[tuple[str, BaseException]] = []
_api_seen: list[tuple[int, int]] = []  # the FFI API version of the last EXECUTE call frame
_forced = contextvars.ContextVar("bamf_host_call_forced", default=False)
MODE_ENV = "BAMF_HOST_CALL"  # "callback": the pure_callback path on every platform (tests)


def key_of(*settings) -> np.ndarray:
    """A stable ``int32[2]`` key of hashable, repr-stable settings (same in every process)."""
    digest = hashlib.sha1(repr(settings).encode()).digest()
    return np.frombuffer(digest[:8], np.int32).copy()


def _view(ptr) -> np.ndarray:
    b = C.cast(ptr, C.POINTER(_Buffer)).contents
    if b.struct_size != C.sizeof(_Buffer):
        raise RuntimeError(f"host_call: XLA passed a buffer of {b.struct_size} bytes, these bindings follow "
                           f"FFI API {_API_VERSIONS[0]} ({C.sizeof(_Buffer)} bytes)")
    if b.dtype not in _DTYPES:
        raise TypeError(f"host_call: XLA dtype code {b.dtype} is not supported")
    shape = tuple(int(b.dims[k]) for k in range(b.rank))
    dt = np.dtype(_DTYPES[b.dtype])
    n = int(np.prod(shape, dtype=np.int64))
    if n == 0:
        return np.zeros(shape, dt)
    raw = np.ctypeslib.as_array(C.cast(b.data, C.POINTER(C.c_uint8)), (n * dt.itemsize,))
    return raw.view(dt).reshape(shape)


def _serve(name: str, args: list[np.ndarray], outs: list[np.ndarray]) -> None:
    """Call the function bound to ``args[0]`` (the key) and write its results into ``outs``.
    Raises nothing: an exception is kept for ``raise_pending`` and the float results are NaN."""
    try:
        key = (int(args[0][0]), int(args[0][1]))
        fn = _bound[name].get(key)
        if fn is None:
            raise RuntimeError(f"host_call {name!r}: no function bound to key {key} in this process")
        with _locks[name]:
            res = fn(*args[1:])
        res = res if isinstance(res, tuple) else (res,)
        if len(res) != len(outs):
            raise RuntimeError(f"host_call {name!r}: the function returned {len(res)} results, the call has {len(outs)}")
        for o, r in zip(outs, res):
            r = np.asarray(r)
            if r.shape != o.shape:
                raise RuntimeError(f"host_call {name!r}: a result has shape {r.shape}, the call declares {o.shape}")
            np.copyto(o, r, casting="same_kind")
    except BaseException as e:  # noqa: BLE001 - nothing may unwind into XLA; re-raised by raise_pending
        _fail(name, e, outs)


def _fail(name: str, e: BaseException, outs: list[np.ndarray]) -> None:
    _pending.append((name, e))
    for o in outs:
        if np.issubdtype(o.dtype, np.floating):
            o.fill(np.nan)


def _frame_api_version(f: _CallFrame) -> tuple[int, int]:
    api = C.cast(f.api, C.POINTER(_Api)).contents
    v = api.api_version
    if v.struct_size != C.sizeof(_ApiVersion):
        raise RuntimeError(f"XLA passed an API version struct of {v.struct_size} bytes, these bindings follow "
                           f"FFI API {_API_VERSIONS[0]} ({C.sizeof(_ApiVersion)} bytes)")
    return int(v.major), int(v.minor)


def _make_handler(name: str):
    def handler(frame_ptr):
        f = frame_ptr.contents
        if f.ext and f.ext.contents.type == _EXT_METADATA:
            md = C.cast(f.ext, C.POINTER(_MetadataExt)).contents.metadata.contents
            md.api_version.struct_size = C.sizeof(_ApiVersion)
            md.api_version.major, md.api_version.minor = _API_VERSIONS[0]
            md.traits = 0
            return
        if f.stage != _STAGE_EXECUTE:
            return
        outs = []
        try:
            if f.struct_size != _FRAME_SIZE:
                raise RuntimeError(f"XLA passed a call frame of {f.struct_size} bytes, these bindings follow "
                                   f"FFI API {_API_VERSIONS[0]} ({_FRAME_SIZE} bytes)")
            version = _frame_api_version(f)
            _api_seen[:] = [version]
            if f.rets.struct_size == C.sizeof(_Seq) == f.args.struct_size:  # a layout to fill NaN into
                outs = [_view(f.rets.ptrs[k]) for k in range(f.rets.size)]
            if version not in _API_VERSIONS:
                raise RuntimeError(f"XLA runs FFI API {version}, these bindings were checked against {_API_VERSIONS}")
            if not outs and f.rets.size:
                raise RuntimeError(f"XLA passed results of {f.rets.struct_size} bytes, these bindings follow "
                                   f"FFI API {_API_VERSIONS[0]} ({C.sizeof(_Seq)} bytes)")
            if any(f.args.types[k] != _ARG_BUFFER for k in range(f.args.size)):
                raise RuntimeError("only buffer operands are supported")
            args = [_view(f.args.ptrs[k]) for k in range(f.args.size)]
        except BaseException as e:  # noqa: BLE001 - as in _serve
            _fail(name, RuntimeError(f"host_call {name!r}: {e}"), outs)
            return
        _serve(name, args, outs)

    return handler


def _callback(name: str, shapes: list[jax.ShapeDtypeStruct]):
    def run(*args):
        outs = [np.zeros(s.shape, s.dtype) for s in shapes]
        _serve(name, [np.asarray(a) for a in args], outs)
        return tuple(outs)

    return run


def bind(name: str, key: np.ndarray, fn: Callable) -> None:
    """Register the target ``name`` (once per process) and bind ``fn`` to ``key`` (``key_of``).
    ``fn`` takes the call's operands after the key as numpy arrays and returns its results."""
    if name not in _targets:
        h = _HANDLER(_make_handler(name))
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(h), platform="cpu")
        _targets[name] = h
        _bound[name] = {}
        _locks[name] = threading.Lock()
    _bound[name][(int(key[0]), int(key[1]))] = fn


@contextlib.contextmanager
def force_callback() -> Iterator[None]:
    """Programs traced inside take the ``jax.pure_callback`` path on every platform (tests)."""
    token = _forced.set(True)
    try:
        yield
    finally:
        _forced.reset(token)


def callback_forced() -> bool:
    """Whether a program traced now takes the callback path on CPU too (``force_callback`` or
    ``BAMF_HOST_CALL=callback``)."""
    mode = os.environ.get(MODE_ENV, "")
    if mode not in ("", "auto", "callback"):
        raise ValueError(f"{MODE_ENV}={mode!r}: expected 'auto' (custom call on CPU, callback elsewhere) or 'callback'")
    return _forced.get() or mode == "callback"


def call(name: str, key: np.ndarray, result_shapes, *operands, vmap_method: str = "sequential"):
    """The host stage ``name`` on ``operands`` (traced), with the binding ``key``: the custom
    call on CPU, ``jax.pure_callback`` on other platforms (module doc)."""
    flat, tree = jax.tree.flatten(result_shapes)

    def ffi(*ops):
        return tuple(jax.tree.leaves(jax.ffi.ffi_call(name, result_shapes, vmap_method=vmap_method)(*ops)))

    def callback(*ops):
        return tuple(jax.pure_callback(_callback(name, flat), tuple(flat), *ops, vmap_method=vmap_method))

    ops = (jnp.asarray(key, jnp.int32), *operands)
    outs = callback(*ops) if callback_forced() else jax.lax.platform_dependent(*ops, cpu=ffi, default=callback)
    return jax.tree.unflatten(tree, outs)


def api_version_seen() -> tuple[int, int] | None:
    """The FFI API version XLA passed to the last custom call executed (None before one ran)."""
    return _api_seen[0] if _api_seen else None


def raise_pending() -> None:
    """Re-raise the first exception a handler kept since the last call (then forget them)."""
    if _pending:
        name, e = _pending[0]
        _pending.clear()
        raise RuntimeError(f"the host stage {name!r} failed inside the jitted step: {e!r}") from e
