"""Host stages of the jitted step as named XLA FFI custom calls with Python handlers.

Why not ``jax.pure_callback``: JAX never writes an executable that holds host callbacks to
its persistent compilation cache (``jax/_src/compiler.py``, ``_cache_write``: "Not writing
persistent cache entry ... because it uses host callbacks"), because the callbacks are baked
into the executable. So the step with the DIS provider was compiled anew in every process:
53 s of a 20 s Hilti run on the 2-core development machine (``benchmarks/RESULTS.md``). A
custom call names its target instead; XLA resolves the name when the executable is built or
loaded, so the program is cached like any other and this process's handler serves it.

The handler implements the XLA FFI C API (``xla/ffi/api/c_api.h``, API version 0.3, shipped
under ``jax.ffi.include_dir()``) with ``ctypes``: it answers XLA's metadata query, does
nothing in the stages before EXECUTE, and in EXECUTE reads its operands as numpy views of
the device (host) buffers, calls the bound Python function and copies its results into the
result buffers. ctypes takes the GIL for the call; JAX releases it while a program runs.

A target serves several bindings (e.g. two DIS providers with different settings in one
process): the first operand is an ``int32[2]`` key, a stable digest of the binding's settings
(``key_of``), so the same settings give the same program text and the cache entry is shared
across processes. Exceptions cannot travel through XLA: the handler fills float results
with NaN (which the step reports as non-finite flow), keeps the exception, and
``raise_pending()`` re-raises it on the host; the drivers call it after every chunk.
"""

from __future__ import annotations

import ctypes as C
import hashlib
import threading
from typing import Callable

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


class _MetadataExt(C.Structure):
    _fields_ = [("base", _ExtBase), ("metadata", C.POINTER(_Metadata))]


_API_VERSION = (0, 3)  # XLA_FFI_API_MAJOR / MINOR of the headers these structures follow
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


def key_of(*settings) -> np.ndarray:
    """A stable ``int32[2]`` key of hashable, repr-stable settings (same in every process)."""
    digest = hashlib.sha1(repr(settings).encode()).digest()
    return np.frombuffer(digest[:8], np.int32).copy()


def _view(ptr) -> np.ndarray:
    b = C.cast(ptr, C.POINTER(_Buffer)).contents
    if b.dtype not in _DTYPES:
        raise TypeError(f"host_call: XLA dtype code {b.dtype} is not supported")
    shape = tuple(int(b.dims[k]) for k in range(b.rank))
    dt = np.dtype(_DTYPES[b.dtype])
    n = int(np.prod(shape, dtype=np.int64))
    if n == 0:
        return np.zeros(shape, dt)
    raw = np.ctypeslib.as_array(C.cast(b.data, C.POINTER(C.c_uint8)), (n * dt.itemsize,))
    return raw.view(dt).reshape(shape)


def _make_handler(name: str):
    def handler(frame_ptr):
        f = frame_ptr.contents
        if f.ext and f.ext.contents.type == _EXT_METADATA:
            md = C.cast(f.ext, C.POINTER(_MetadataExt)).contents.metadata.contents
            md.api_version.struct_size = C.sizeof(_ApiVersion)
            md.api_version.major, md.api_version.minor = _API_VERSION
            md.traits = 0
            return None
        if f.stage != _STAGE_EXECUTE:
            return None
        outs = []
        try:
            if f.struct_size != _FRAME_SIZE:
                raise RuntimeError(f"host_call {name!r}: XLA passed a call frame of {f.struct_size} bytes, these "
                                   f"bindings follow FFI API {_API_VERSION} ({_FRAME_SIZE} bytes)")
            if any(f.args.types[k] != _ARG_BUFFER for k in range(f.args.size)):
                raise RuntimeError(f"host_call {name!r}: only buffer operands are supported")
            outs = [_view(f.rets.ptrs[k]) for k in range(f.rets.size)]
            args = [_view(f.args.ptrs[k]) for k in range(f.args.size)]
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
            _pending.append((name, e))
            for o in outs:
                if np.issubdtype(o.dtype, np.floating):
                    o.fill(np.nan)
        return None

    return handler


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


def call(name: str, key: np.ndarray, result_shapes, *operands, vmap_method: str = "sequential"):
    """The custom call ``name`` on ``operands`` (traced), with the binding ``key``."""
    return jax.ffi.ffi_call(name, result_shapes, vmap_method=vmap_method)(jnp.asarray(key, jnp.int32),
                                                                          *operands)


def raise_pending() -> None:
    """Re-raise the first exception a handler kept since the last call (then forget them)."""
    if _pending:
        name, e = _pending[0]
        _pending.clear()
        raise RuntimeError(f"the host stage {name!r} failed inside the jitted step: {e!r}") from e
