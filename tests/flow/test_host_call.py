"""Host stages as named custom calls (``bamf_jax.flow.host_call``): results under jit, vmap and
scan; errors re-raised on the host; the program kept in the persistent compilation cache (a
fresh process loads it: JAX's own cache-hit event), which ``jax.pure_callback`` never is; the
in-graph DIS provider equals the host ``ClassicalFlow``. The ``jax.pure_callback`` path of
other platforms, forced on this CPU, gives the same bits. The ctypes structures match the
installed jaxlib's FFI header, and the handler refuses an API version it was not written for."""

from __future__ import annotations

import ctypes as C
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bamf_jax.flow import ClassicalFlow, host_call
from bamf_jax.flow.classical import ClassicalProvider
from bamf_jax.flow.graph import EdgeQuery, KeyframeView

KEY = host_call.key_of("test_host_call", 1)


def _affine(x, s):
    return (np.asarray(x, np.float64) * 2.0 + s[0]).astype(np.float32), np.int32(x.size)


host_call.bind("bamf_test_affine", KEY, _affine)


def _call(x, s):
    return host_call.call("bamf_test_affine", KEY, (jax.ShapeDtypeStruct(x.shape, jnp.float32),
                                                    jax.ShapeDtypeStruct((), jnp.int32)), x, s)


@pytest.fixture(params=["ffi", "callback"])
def mode(request):
    """Both paths of ``host_call.call`` on this CPU: the custom call, and the callback of other platforms."""
    if request.param == "ffi":
        yield "ffi"
    else:
        with host_call.force_callback():
            yield "callback"


def _targets(f, *args) -> list[str]:
    # a fresh function: jit's trace cache does not see the mode, a traced program keeps its path
    return re.findall(r"custom_call @(\w+)", jax.jit(lambda *a: f(*a)).lower(*args).as_text())


def test_each_path_lowers_to_its_own_call(mode):
    """On CPU only the custom call is in the program (no host callback, so it is cached);
    forced, only the callback."""
    x, s = jnp.ones((2, 3), jnp.float32), jnp.zeros((1,), jnp.float32)
    assert _targets(_call, x, s) == (["bamf_test_affine"] if mode == "ffi" else ["xla_ffi_python_cpu_callback"])


def test_the_mode_is_checked_when_traced(monkeypatch):
    monkeypatch.setenv(host_call.MODE_ENV, "gpu")
    with pytest.raises(ValueError, match="BAMF_HOST_CALL='gpu'"):
        jax.jit(lambda x, s: _call(x, s)).lower(jnp.ones((2,), jnp.float32), jnp.zeros((1,), jnp.float32))
    monkeypatch.setenv(host_call.MODE_ENV, "callback")
    assert _targets(_call, jnp.ones((2,), jnp.float32), jnp.zeros((1,), jnp.float32)) == ["xla_ffi_python_cpu_callback"]


def test_results_under_jit_vmap_and_scan(mode):
    x = jnp.arange(6.0, dtype=jnp.float32).reshape(2, 3)
    s = jnp.asarray([0.5], jnp.float32)
    y, n = jax.jit(lambda x, s: _call(x, s))(x, s)
    np.testing.assert_array_equal(np.asarray(y), np.asarray(x) * 2 + 0.5)
    assert int(n) == 6
    xb = jnp.stack([x, x + 1, x + 2])
    yb, nb = jax.jit(jax.vmap(_call, in_axes=(0, None)))(xb, s)
    np.testing.assert_array_equal(np.asarray(yb), np.asarray(xb) * 2 + 0.5)
    assert np.asarray(nb).tolist() == [6, 6, 6]

    def body(c, xi):
        y, _ = _call(xi + c, s)
        return c + 1.0, jnp.sum(y)

    _, sums = jax.jit(lambda xs: jax.lax.scan(body, jnp.zeros((), jnp.float32), xs))(xb)
    np.testing.assert_allclose(np.asarray(sums), [np.sum((np.asarray(xb[k]) + k) * 2 + 0.5) for k in range(3)])


def test_an_error_in_the_host_function_is_raised_on_the_host(mode):
    key = host_call.key_of("test_host_call", "fails")

    def fails(x):
        raise ValueError("bad image in camera 3")

    host_call.bind("bamf_test_fails", key, fails)
    y = jax.jit(lambda x: host_call.call("bamf_test_fails", key, jax.ShapeDtypeStruct(x.shape, jnp.float32), x))(
        jnp.ones((3,), jnp.float32))
    assert np.isnan(np.asarray(y)).all(), "float results of a failed call are NaN"
    with pytest.raises(RuntimeError, match="bad image in camera 3"):
        host_call.raise_pending()
    host_call.raise_pending()  # raised once, then cleared


def test_a_key_without_a_function_is_an_error(mode):
    other = host_call.key_of("test_host_call", "unbound")
    jax.jit(lambda x: host_call.call("bamf_test_affine", other, (jax.ShapeDtypeStruct(x.shape, jnp.float32),
                                                                 jax.ShapeDtypeStruct((), jnp.int32)), x,
                                     jnp.zeros((1,), jnp.float32)))(jnp.ones((2,), jnp.float32))
    with pytest.raises(RuntimeError, match="no function bound"):
        host_call.raise_pending()


_CHILD = textwrap.dedent("""
    import sys
    import jax, jax.numpy as jnp, numpy as np
    from jax._src import monitoring
    jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    events = []
    monitoring.register_event_listener(lambda name, **kw: events.append(name))
    from bamf_jax.flow import host_call
    key = host_call.key_of("test_host_call", "cache")
    host_call.bind("bamf_test_cache", key, lambda x: x + 1)
    kind = sys.argv[2]

    def host(x):
        if kind == "ffi":
            return host_call.call("bamf_test_cache", key, jax.ShapeDtypeStruct(x.shape, x.dtype), x)
        return jax.pure_callback(lambda a: np.asarray(a) + 1, jax.ShapeDtypeStruct(x.shape, x.dtype), x)

    def stepper(x):
        return jax.lax.scan(lambda c, _: (host(c) * 0.5, None), x, jnp.arange(3))[0]

    y = np.asarray(jax.jit(stepper)(jnp.full((4,), 8.0, jnp.float32)))
    host_call.raise_pending()
    hits = sum(e == "/jax/compilation_cache/cache_hits" for e in events)
    print(float(y[0]), hits)
""")


def _child(cache, kind):
    out = subprocess.run([sys.executable, "-c", _CHILD, str(cache), kind], capture_output=True, text=True, check=True)
    y, hits = out.stdout.split()
    return float(y), int(hits)


def test_the_program_is_loaded_from_the_persistent_cache_in_a_new_process(tmp_path):
    """The reason for custom calls: the program is written to the cache and a second process
    loads it (and its call reaches that process's function). With ``jax.pure_callback`` JAX
    before 0.12 never writes it; 0.12 does (checked: both ways the second process computes
    the same value, and the step program is a cache hit exactly when it was written)."""
    expect = ((((8.0 + 1) * 0.5) + 1) * 0.5 + 1) * 0.5

    def entries(d):
        return [p.name for p in d.iterdir() if p.name.startswith("jit_stepper-")] if d.is_dir() else []

    y1, hits1 = _child(tmp_path / "ffi", "ffi")
    assert len(entries(tmp_path / "ffi")) == 1
    y2, hits2 = _child(tmp_path / "ffi", "ffi")
    assert y1 == y2 == pytest.approx(expect)
    y3, _ = _child(tmp_path / "cb", "callback")
    y4, cb_hits2 = _child(tmp_path / "cb", "callback")
    assert y3 == y4 == pytest.approx(expect)
    cb_cached = bool(entries(tmp_path / "cb"))
    if tuple(int(v) for v in jax.__version__.split(".")[:2]) < (0, 12):
        assert not cb_cached, "JAX started caching host callbacks: host_call may no longer be needed"
    # the helper programs (jnp.full, ...) hit in both; the step program with custom calls always
    assert hits1 == 0 and hits2 == cb_hits2 + (0 if cb_cached else 1)


def test_the_in_graph_dis_provider_equals_the_host_flow(flow_scene, mode):
    """ClassicalProvider.correspond / mean_flow inside jit against ClassicalFlow called directly,
    bit for bit on both paths: the edges marked new are computed, the others keep their stored rows."""
    masks = flow_scene.rig.lens_masks()
    prov = ClassicalProvider(ClassicalFlow(masks))
    ref = ClassicalFlow(masks)
    imgs = np.stack([flow_scene.syn.images[k] for k in (0, 2, 4)])  # window of 3 keyframes (N, cams, H, W)
    h, w = flow_scene.grid.shape[:2]
    edges_ij = [(0, 1, 0, 0), (1, 2, 1, 1), (2, 0, 0, 1), (1, 1, 0, 1)]
    E = len(edges_ij) + 1  # one padding row
    ii, jj, ca, cb = (jnp.asarray([e[k] for e in edges_ij] + [0], jnp.int32) for k in range(4))
    valid = jnp.asarray([True] * len(edges_ij) + [False])
    new = jnp.asarray([True, True, False, True, True])
    stored = jnp.full((6, h, w, 2), 7.0, jnp.float32)
    q = EdgeQuery(rows=jnp.arange(E, dtype=jnp.int32), ii=ii, jj=jj, ca=ca, cb=cb, valid=valid,
                  coords=jnp.zeros((E, h, w, 2), jnp.float32), cvalid=jnp.ones((E, h, w), bool), new=new)
    win = KeyframeView(key=jnp.arange(3), images=jnp.asarray(imgs), feats={}, T_w_b=jnp.zeros((3, 7)))
    def correspond(win, q):
        return prov.correspond(None, None, win, {"target": stored, "weight": stored}, q)

    assert "xla_ffi_python_cpu_callback" in _targets(correspond, win, q) or mode == "ffi"
    tgt, wgt, _, store = jax.jit(correspond)(win, q)
    for e, (i, j, a, b) in enumerate(edges_ij):
        if bool(new[e]):
            t_ref, w_ref = ref._edge(imgs[i, a], imgs[j, b], a, b, None)
            np.testing.assert_array_equal(np.asarray(tgt[e]), t_ref)
            np.testing.assert_array_equal(np.asarray(wgt[e]), w_ref)
        else:
            assert np.all(np.asarray(tgt[e]) == 7.0), "a row seen before keeps its stored flow"
    np.testing.assert_array_equal(np.asarray(store["target"][:4]), np.asarray(tgt[:4]))
    assert np.all(np.asarray(store["target"][4:]) == 7.0), "the padding row writes nothing"
    kf = KeyframeView(key=jnp.asarray(0), images=jnp.asarray(imgs[0]), feats={}, T_w_b=jnp.zeros((7,)))
    fr = KeyframeView(key=jnp.asarray(1), images=jnp.asarray(imgs[2]), feats={}, T_w_b=jnp.zeros((7,)))
    mf = jax.jit(lambda kf, fr: prov.mean_flow(None, None, kf, None, fr))(kf, fr)
    host_call.raise_pending()
    assert float(mf) == pytest.approx(ref.mean_flow_images(imgs[0, 0], imgs[2, 0]), rel=1e-6)


# --- the FFI structures against the installed jaxlib ----------------------------------------
_HEADER = Path(jax.ffi.include_dir()) / "xla" / "ffi" / "api" / "c_api.h"
# the extension head's name: XLA_FFI_Extension_Base up to API 0.3, XLA_FFI_InternalExtension after
_EXT = next(n for n in ("XLA_FFI_InternalExtension", "XLA_FFI_Extension_Base")
            if f"XLA_FFI_DEFINE_STRUCT_TRAITS({n}," in _HEADER.read_text())
# header struct -> the size these bindings give it (up to its STRUCT_SIZE last field)
_SIZES = {
    _EXT: C.sizeof(host_call._ExtBase),
    "XLA_FFI_Api_Version": C.sizeof(host_call._ApiVersion),
    "XLA_FFI_Buffer": C.sizeof(host_call._Buffer),
    "XLA_FFI_Args": C.sizeof(host_call._Seq),
    "XLA_FFI_Rets": C.sizeof(host_call._Seq),
    "XLA_FFI_Attrs": C.sizeof(host_call._Attrs),
    "XLA_FFI_CallFrame": host_call._FRAME_SIZE,
    "XLA_FFI_Metadata": host_call._Metadata.traits.offset + C.sizeof(C.c_uint32),
    "XLA_FFI_Metadata_Extension": C.sizeof(host_call._MetadataExt),
}


def test_the_bindings_follow_the_installed_ffi_header():
    """The header's XLA_FFI_API_MAJOR/MINOR is one of ``_API_VERSIONS``; if jaxlib moves on,
    re-check the ctypes structures against its c_api.h and update the versions in the module doc."""
    text = _HEADER.read_text()
    major, minor = (int(re.search(rf"#define XLA_FFI_API_{k} (\d+)", text).group(1)) for k in ("MAJOR", "MINOR"))
    assert (major, minor) in host_call._API_VERSIONS, f"{_HEADER} is FFI API {(major, minor)}"
    for name in _SIZES:
        assert f"XLA_FFI_DEFINE_STRUCT_TRAITS({name}," in text, name


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler to evaluate the header's STRUCT_SIZE")
def test_the_structure_sizes_are_the_headers(tmp_path):
    src = tmp_path / "sizes.c"
    src.write_text("#include <stdio.h>\n#include <stddef.h>\n#include \"xla/ffi/api/c_api.h\"\nint main(void) {\n"
                   + "".join(f'  printf("{n} %zu\\n", (size_t){n}_STRUCT_SIZE);\n' for n in _SIZES) + "  return 0;\n}\n")
    subprocess.run(["cc", "-I", jax.ffi.include_dir(), str(src), "-o", str(tmp_path / "sizes")], check=True)
    out = subprocess.run([str(tmp_path / "sizes")], capture_output=True, text=True, check=True).stdout
    header = {n: int(v) for n, v in (line.split() for line in out.splitlines())}
    assert header == _SIZES


def test_the_run_time_api_version_is_the_headers_and_another_is_refused(monkeypatch):
    """The handler reads the version XLA passes in the call frame; one the bindings were not
    written for is an error kept for ``raise_pending`` (NaN results), not a crash."""
    x, s = jnp.ones((2,), jnp.float32), jnp.zeros((1,), jnp.float32)
    jax.block_until_ready(jax.jit(lambda x, s: _call(x, s))(x, s))
    host_call.raise_pending()
    text = _HEADER.read_text()
    assert host_call.api_version_seen() == tuple(
        int(re.search(rf"#define XLA_FFI_API_{k} (\d+)", text).group(1)) for k in ("MAJOR", "MINOR"))
    monkeypatch.setattr(host_call, "_API_VERSIONS", ((0, 99),))
    y, _ = jax.jit(lambda x, s: _call(x * 1, s))(x, s)
    assert np.isnan(np.asarray(y)).all()
    with pytest.raises(RuntimeError, match=r"checked against \(\(0, 99\),\)"):
        host_call.raise_pending()
