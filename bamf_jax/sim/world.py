"""Synthetic indoor worlds: axis-aligned boxes with procedural textures, and scene presets.

A :class:`World` is a list of axis-aligned boxes. A box is either *solid* (furniture, pillars,
interior walls, stair steps: a ray from outside enters it) or a *shell* (a room seen from the
inside: a ray leaves it through a wall). Planes are thin solid boxes. Every box face has its own
texture parameters, so single walls can be made low-texture.

Texture is a deterministic function of the world point on a face (multi-octave value noise, soft
blobs and an optional soft checker), evaluated analytically at the ray's hit point. The same
surface point therefore has the same intensity in every view: the photometric ground truth the
renderer tests rely on.

Face index ``f = 2*axis + side`` (side 0: the face at ``lo[axis]``, 1: at ``hi[axis]``), so
for the room shell ``f = 4`` is the floor and ``f = 5`` the ceiling (world z up).
"""

from __future__ import annotations

from dataclasses import dataclass

import flax.struct
import jax.numpy as jnp
import numpy as np

NUM_FACES = 6
FLOOR, CEILING = 4, 5

# Texture defaults. The finest noise cell is ``1 / (freq * 2**(OCTAVES-1))`` metres.
OCTAVES = 4
DEFAULT_FREQ = 5.0  # cycles per metre of the coarsest octave -> 2.5 cm finest cells
DEFAULT_CONTRAST = 0.55
LOW_TEXTURE_CONTRAST = 0.03


@flax.struct.dataclass
class World:
    """Axis-aligned boxes and per-face texture parameters (numpy leaves; B boxes, static count).

    ``lo``, ``hi`` (B,3) metres, world frame (z up); ``seed`` (B,6) uint32 per-face texture seeds; ``base`` (B,6) mean intensity in
    [0,1]; ``contrast`` (B,6) texture amplitude (about 0.03 is "low texture"); ``freq`` (B,6)
    cycles/metre of the coarsest noise octave; ``checker`` (B,6) amplitude of a soft checker.
    Static: ``shell`` one bool per box, True for a room seen from inside; ``names`` one label
    per box, for presets and messages.
    """

    lo: np.ndarray
    hi: np.ndarray
    seed: np.ndarray
    base: np.ndarray
    contrast: np.ndarray
    freq: np.ndarray
    checker: np.ndarray
    tex_period: np.ndarray | None = None
    """(B,3) metres or None: texture coordinates of box b wrap with this period per axis (0: no
    wrap), so translated copies of a box look identical (:func:`twin_rooms`)."""
    shell: tuple[bool, ...] = flax.struct.field(pytree_node=False, default=())
    names: tuple[str, ...] = flax.struct.field(pytree_node=False, default=())

    @property
    def num_boxes(self) -> int:
        return int(self.lo.shape[0])

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the union of all boxes."""
        return self.lo.min(axis=0), self.hi.max(axis=0)

    def index(self, name: str) -> int:
        if name not in self.names:
            raise ValueError(f"World: no box named {name!r} (have {', '.join(self.names)})")
        return self.names.index(name)

    def with_face(self, box: str | int, face: int | None = None, *, contrast: float | None = None,
                  base: float | None = None, freq: float | None = None,
                  checker: float | None = None, seed: int | None = None) -> World:
        """A copy with texture parameters of one face (or all faces of ``box`` if ``face`` is None)."""
        b = self.index(box) if isinstance(box, str) else int(box)
        faces = slice(None) if face is None else int(face)
        out = {}
        for key, val in (("contrast", contrast), ("base", base), ("freq", freq), ("checker", checker), ("seed", seed)):
            arr = np.array(getattr(self, key))
            if val is not None:
                arr[b, faces] = val
            out[key] = arr
        return self.replace(**out)

    def inside_solid(self, p: np.ndarray, clearance: float = 0.0) -> np.ndarray:
        """(...,3) -> (...) bool: the point is within ``clearance`` of a solid box or outside
        every shell by less than ``clearance`` (i.e. not a valid camera position)."""
        p = np.asarray(p, np.float64)[..., None, :]
        lo, hi = np.asarray(self.lo, np.float64), np.asarray(self.hi, np.float64)
        shell = np.asarray(self.shell, bool)
        in_solid = np.all((p > lo - clearance) & (p < hi + clearance), axis=-1) & ~shell
        in_shell = np.all((p > lo + clearance) & (p < hi - clearance), axis=-1) & shell
        return in_solid.any(-1) | ~in_shell.any(-1)


@dataclass
class WorldBuilder:
    """Host-side helper that accumulates boxes with seeded per-face textures."""

    seed: int = 0
    freq: float = DEFAULT_FREQ
    contrast: float = DEFAULT_CONTRAST

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._rows: list[tuple] = []

    def add(self, name: str, lo, hi, *, shell: bool = False, contrast: float | None = None,
            checker: float | None = None, base: float | None = None) -> WorldBuilder:
        lo = np.asarray(lo, np.float64)
        hi = np.asarray(hi, np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
            raise ValueError(f"World box {name!r}: need lo < hi per axis, got lo={lo}, hi={hi}")
        r = self._rng
        c = self.contrast if contrast is None else contrast
        rows = (
            name, lo, hi, shell,
            r.integers(1, 2**31, NUM_FACES).astype(np.uint32),
            np.full(NUM_FACES, 0.5) + (r.uniform(-0.15, 0.15, NUM_FACES) if base is None else base - 0.5),
            np.full(NUM_FACES, c) * r.uniform(0.85, 1.0, NUM_FACES),
            np.full(NUM_FACES, self.freq) * r.uniform(0.8, 1.25, NUM_FACES),
            (r.uniform(0.0, 0.3, NUM_FACES) * (r.uniform(size=NUM_FACES) < 0.5)) if checker is None
            else np.full(NUM_FACES, checker),
        )
        self._rows.append(rows)
        return self

    def build(self) -> World:
        if not self._rows:
            raise ValueError("World: no boxes")
        cols = list(zip(*self._rows))
        return World(
            lo=np.stack(cols[1]).astype(np.float32), hi=np.stack(cols[2]).astype(np.float32),
            shell=tuple(bool(x) for x in cols[3]), seed=np.stack(cols[4]).astype(np.uint32),
            base=np.stack(cols[5]).astype(np.float32), contrast=np.stack(cols[6]).astype(np.float32),
            freq=np.stack(cols[7]).astype(np.float32), checker=np.stack(cols[8]).astype(np.float32),
            names=tuple(cols[0]),
        )


# ---------------------------------------------------------------------------------------------
# Texture (JAX, elementwise; evaluated at the hit point by the renderer)

def wrap(x, period):
    """``x`` wrapped into ``[0, period)`` where ``period > 0``, unchanged where it is 0 (numpy or
    JAX arrays; the texture coordinate of boxes with a ``tex_period``)."""
    xp = jnp if isinstance(x, jnp.ndarray) or isinstance(period, jnp.ndarray) else np
    safe = xp.where(period > 0, period, 1.0)
    return xp.where(period > 0, x - safe * xp.floor(x / safe), x)


def _hash(ix: jnp.ndarray, iy: jnp.ndarray, seed: jnp.ndarray) -> jnp.ndarray:
    """Integer lattice hash -> [0, 1). Wrapping uint32 arithmetic (xxHash-style mixing)."""
    h = (ix.astype(jnp.uint32) * jnp.uint32(0x9E3779B1) + iy.astype(jnp.uint32) * jnp.uint32(0x85EBCA77)
         + seed * jnp.uint32(0xC2B2AE3D))
    h = (h ^ (h >> 15)) * jnp.uint32(0x2C1B3C6D)
    h = (h ^ (h >> 12)) * jnp.uint32(0x297A2D39)
    h = h ^ (h >> 15)
    return (h >> 8).astype(jnp.float32) * (1.0 / 16777216.0)


def value_noise(x: jnp.ndarray, y: jnp.ndarray, seed: jnp.ndarray) -> jnp.ndarray:
    """C1 value noise on the integer lattice, in [0, 1]."""
    fx0 = jnp.floor(x)
    fy0 = jnp.floor(y)
    fx = x - fx0
    fy = y - fy0
    ix = fx0.astype(jnp.int32)
    iy = fy0.astype(jnp.int32)
    ux = fx * fx * (3.0 - 2.0 * fx)
    uy = fy * fy * (3.0 - 2.0 * fy)
    a = _hash(ix, iy, seed)
    b = _hash(ix + 1, iy, seed)
    c = _hash(ix, iy + 1, seed)
    d = _hash(ix + 1, iy + 1, seed)
    return a + (b - a) * ux + (c - a) * uy + (a - b - c + d) * ux * uy


def _smoothstep(e0: float, e1: float, x: jnp.ndarray) -> jnp.ndarray:
    t = jnp.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _wave(x: jnp.ndarray) -> jnp.ndarray:
    """A C1 piecewise-parabolic stand-in for sin(2πx): ±4f(1-f) on half periods (cheaper than
    sin on CPU, and the texture only needs a smooth periodic wave)."""
    k = jnp.floor(2.0 * x)
    f = 2.0 * x - k
    sgn = 1.0 - 2.0 * (k - 2.0 * jnp.floor(0.5 * k))
    return sgn * 4.0 * f * (1.0 - f)


def texture(u: jnp.ndarray, v: jnp.ndarray, seed: jnp.ndarray, base: jnp.ndarray,
            contrast: jnp.ndarray, freq: jnp.ndarray, checker: jnp.ndarray,
            octaves: int = OCTAVES) -> jnp.ndarray:
    """Intensity in [0, 1] at face coordinates ``(u, v)`` metres (all args broadcast, same shape).

    Multi-octave value noise (weights 0.8^k) + large soft blobs + an optional soft checker.
    """
    n = jnp.zeros_like(u)
    wsum = 0.0
    for k in range(octaves):
        f = freq * float(2**k)
        w = 0.8**k  # a flat-ish spectrum: fine detail for dense flow, not just large blotches
        n = n + w * value_noise(u * f, v * f, seed + jnp.uint32(k))
        wsum += w
    n = n * (1.0 / wsum)
    blobs = _smoothstep(0.4, 0.6, value_noise(u * (freq * 0.25), v * (freq * 0.25), seed + jnp.uint32(97)))
    # Soft checker (squares of 1/freq metres); smooth to avoid aliasing at its edges.
    cu = _wave(u * (freq * 0.25))
    cv = _wave(v * (freq * 0.25))
    chk = _smoothstep(-0.25, 0.25, cu * cv)
    val = base + contrast * (2.2 * (n - 0.5) + 0.4 * (blobs - 0.5)) + checker * (chk - 0.5)
    return jnp.clip(val, 0.02, 0.98)


# ---------------------------------------------------------------------------------------------
# Presets

def room(size=(6.0, 5.0, 3.0), origin=(0.0, 0.0, 0.0), *, seed: int = 0, clutter: int = 8,
         keep_clear: np.ndarray | None = None, clearance: float = 0.5,
         freq: float = DEFAULT_FREQ, contrast: float = DEFAULT_CONTRAST,
         low_texture: tuple[str, ...] = ()) -> World:
    """A room shell ``[origin, origin + size]`` with ``clutter`` boxes (furniture, pillars) on the
    floor and the walls. ``keep_clear`` (N,3): points (e.g. a trajectory) that no box may come
    within ``clearance`` of. ``low_texture``: face names among ``floor, ceiling, wall_x0,
    wall_x1, wall_y0, wall_y1`` and box names (``box3``) to render nearly textureless."""
    o = np.asarray(origin, np.float64)
    s = np.asarray(size, np.float64)
    wb = WorldBuilder(seed=seed, freq=freq, contrast=contrast)
    wb.add("room", o, o + s, shell=True)
    _add_clutter(wb, o, o + s, clutter, keep_clear, clearance, np.random.default_rng(seed + 1))
    return _apply_low_texture(wb.build(), low_texture)


def corridor(length: float = 20.0, width: float = 2.2, height: float = 2.8, *, seed: int = 0,
             pillars: int = 6, freq: float = DEFAULT_FREQ, contrast: float = DEFAULT_CONTRAST,
             low_texture: tuple[str, ...] = ()) -> World:
    """A long corridor along x, ``[0, length] x [0, width] x [0, height]``, with pillars
    alternating on both walls and a door recess every few metres."""
    wb = WorldBuilder(seed=seed, freq=freq, contrast=contrast)
    wb.add("room", (0.0, 0.0, 0.0), (length, width, height), shell=True)
    for i in range(pillars):
        x = (i + 0.5) * length / pillars
        y0 = 0.0 if i % 2 == 0 else width - 0.25
        wb.add(f"pillar{i}", (x - 0.2, y0, 0.0), (x + 0.2, y0 + 0.25, height))
    return _apply_low_texture(wb.build(), low_texture)


def floor_plan(rooms_x: int = 2, rooms_y: int = 2, room_size=(5.0, 4.0), height: float = 2.8, *,
               seed: int = 0, door: float = 1.2, wall: float = 0.12, clutter_per_room: int = 3,
               keep_clear: np.ndarray | None = None, clearance: float = 0.5,
               freq: float = DEFAULT_FREQ, contrast: float = DEFAULT_CONTRAST,
               low_texture: tuple[str, ...] = ()) -> World:
    """A multi-room floor: a grid of ``rooms_x x rooms_y`` rooms inside one shell, separated by
    interior walls with a door opening (full height minus a lintel) in the middle of each."""
    W, D = room_size
    X, Y = rooms_x * W, rooms_y * D
    wb = WorldBuilder(seed=seed, freq=freq, contrast=contrast)
    wb.add("room", (0.0, 0.0, 0.0), (X, Y, height), shell=True)
    lintel = min(2.1, height - 0.1)
    for i in range(1, rooms_x):  # walls at x = i*W, one door per room along y
        x = i * W
        for j in range(rooms_y):
            y0, y1 = j * D, (j + 1) * D
            yc = 0.5 * (y0 + y1)
            wb.add(f"wallx{i}_{j}a", (x - wall / 2, y0, 0.0), (x + wall / 2, yc - door / 2, height))
            wb.add(f"wallx{i}_{j}b", (x - wall / 2, yc + door / 2, 0.0), (x + wall / 2, y1, height))
            wb.add(f"wallx{i}_{j}l", (x - wall / 2, yc - door / 2, lintel), (x + wall / 2, yc + door / 2, height))
    for j in range(1, rooms_y):
        y = j * D
        for i in range(rooms_x):
            x0, x1 = i * W, (i + 1) * W
            xc = 0.5 * (x0 + x1)
            wb.add(f"wally{j}_{i}a", (x0, y - wall / 2, 0.0), (xc - door / 2, y + wall / 2, height))
            wb.add(f"wally{j}_{i}b", (xc + door / 2, y - wall / 2, 0.0), (x1, y + wall / 2, height))
            wb.add(f"wally{j}_{i}l", (xc - door / 2, y - wall / 2, lintel), (xc + door / 2, y + wall / 2, height))
    rng = np.random.default_rng(seed + 1)
    for i in range(rooms_x):
        for j in range(rooms_y):
            lo = np.array([i * W + wall, j * D + wall, 0.0])
            hi = np.array([(i + 1) * W - wall, (j + 1) * D - wall, height])
            _add_clutter(wb, lo, hi, clutter_per_room, keep_clear, clearance, rng, prefix=f"r{i}{j}_",
                         door_clear=door)
    return _apply_low_texture(wb.build(), low_texture)


def twin_rooms(room_size=(5.0, 4.0), height: float = 2.8, *, seed: int = 0, door: float = 1.2, wall: float = 0.12,
               clutter: int = 5, keep_clear: np.ndarray | None = None, clearance: float = 0.5,
               freq: float = DEFAULT_FREQ, contrast: float = DEFAULT_CONTRAST) -> World:
    """Two identical rooms side by side along x, joined by a door: room A ``[0, W]``, room B
    ``[W + wall, 2W + wall]`` (``W, D = room_size``), B a copy of A translated by ``P = W + wall``
    (same furniture, same textures: every box's texture wraps with period ``P`` in x, and the
    walls' faces are paired so that B's walls look like A's). Only the door differs (on A's +x
    wall, on B's −x wall). The repeated-texture trap for appearance retrieval: a keyframe in B
    matches its twin in A, and only the pose graph can tell them apart.

    ``keep_clear``: trajectory points in either room; furniture stays ``clearance`` away from
    them and from their images in the other room."""
    W, D = room_size
    P = W + wall
    wb = WorldBuilder(seed=seed, freq=freq, contrast=contrast)
    wb.add("room", (0.0, 0.0, 0.0), (2 * W + wall, D, height), shell=True)
    lintel = min(2.1, height - 0.1)
    yc = 0.5 * D
    wb.add("div_a", (W, 0.0, 0.0), (P, yc - door / 2, height))
    wb.add("div_b", (W, yc + door / 2, 0.0), (P, D, height))
    wb.add("div_l", (W, yc - door / 2, lintel), (P, yc + door / 2, height))
    kc = None
    if keep_clear is not None:
        k = np.asarray(keep_clear, np.float64).reshape(-1, 3)
        kc = np.concatenate([k, k - [P, 0.0, 0.0], k + [P, 0.0, 0.0]])
    n0 = len(wb._rows)
    _add_clutter(wb, np.array([wall, 0.0, 0.0]), np.array([W - wall, D, height]), clutter, kc, clearance,
                 np.random.default_rng(seed + 1), prefix="a_")
    for row in list(wb._rows[n0:]):  # B's furniture: A's, translated, same texture parameters
        name, lo, hi, shell, *tex = row
        wb._rows.append((name.replace("a_", "b_", 1), lo + [P, 0.0, 0.0], hi + [P, 0.0, 0.0], shell, *tex))
    w = wb.build()
    seed_, base, con, fr, chk = (np.array(getattr(w, k)) for k in ("seed", "base", "contrast", "freq", "checker"))
    r, divs = w.index("room"), [w.index(n) for n in ("div_a", "div_b", "div_l")]
    for arr in (seed_, base, con, fr, chk):
        for d in divs:
            arr[d, 0] = arr[divs[0], 0]  # A's +x wall: one texture over the three divider boxes
            arr[d, 1] = arr[r, 0]  # B's −x wall looks like A's −x wall
        arr[r, 1] = arr[divs[0], 0]  # B's +x wall looks like A's +x wall
    period = np.zeros((w.num_boxes, 3), np.float32)
    period[:, 0] = P
    return w.replace(seed=seed_, base=base, contrast=con, freq=fr, checker=chk, tex_period=period)


def stairs(steps: int = 8, step_rise: float = 0.18, step_run: float = 0.3, width: float = 1.2,
           origin=(0.0, 0.0, 0.0)) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Boxes of a straight staircase rising along +x (to add to a builder or a preset)."""
    o = np.asarray(origin, np.float64)
    return [(f"step{k}", o + [k * step_run, 0.0, 0.0], o + [(k + 1) * step_run, width, (k + 1) * step_rise])
            for k in range(steps)]


def room_with_stairs(size=(8.0, 5.0, 3.5), *, seed: int = 0, keep_clear: np.ndarray | None = None,
                     clearance: float = 0.5, freq: float = DEFAULT_FREQ,
                     contrast: float = DEFAULT_CONTRAST) -> World:
    """A room with a staircase along one wall plus a little clutter."""
    s = np.asarray(size, np.float64)
    wb = WorldBuilder(seed=seed, freq=freq, contrast=contrast)
    wb.add("room", (0.0, 0.0, 0.0), s, shell=True)
    for name, lo, hi in stairs(steps=int(min(10, (s[2] - 1.0) / 0.18)), origin=(0.5, s[1] - 1.3, 0.0)):
        wb.add(name, lo, hi)
    _add_clutter(wb, np.zeros(3), s, 4, keep_clear, clearance, np.random.default_rng(seed + 1))
    return wb.build()


def fit_room(positions: np.ndarray, *, margin: float = 1.5, min_size=(4.0, 4.0, 2.6), seed: int = 0,
             clutter: int = 8, clearance: float = 0.5, freq: float = DEFAULT_FREQ,
             contrast: float = DEFAULT_CONTRAST, low_texture: tuple[str, ...] = ()) -> World:
    """A room around a trajectory: its bounding box plus ``margin`` (at least ``min_size``),
    the floor ``margin`` below the lowest point (at most 1.6 m), clutter kept ``clearance``
    away from every trajectory point."""
    p = np.asarray(positions, np.float64).reshape(-1, 3)
    lo, hi = p.min(0) - margin, p.max(0) + margin
    lo[2] = p[:, 2].min() - min(margin, 1.6)
    hi[2] = max(hi[2], lo[2] + min_size[2])
    c = 0.5 * (lo + hi)
    half = np.maximum(0.5 * (hi - lo), 0.5 * np.asarray(min_size))
    lo[:2], hi[:2] = c[:2] - half[:2], c[:2] + half[:2]
    return room(hi - lo, lo, seed=seed, clutter=clutter, keep_clear=p, clearance=clearance, freq=freq,
                contrast=contrast, low_texture=low_texture)


def _add_clutter(wb: WorldBuilder, lo: np.ndarray, hi: np.ndarray, n: int, keep_clear, clearance: float,
                 rng: np.random.Generator, prefix: str = "", door_clear: float = 0.0) -> None:
    kc = None if keep_clear is None else np.asarray(keep_clear, np.float64).reshape(-1, 3)
    size = hi - lo
    placed = 0
    for _ in range(60 * max(n, 1)):
        if placed >= n:
            break
        kind = rng.integers(3)
        if kind == 0:  # furniture on the floor
            ext = rng.uniform([0.4, 0.4, 0.4], [1.2, 1.2, 1.2])
            b0 = np.array([*rng.uniform(lo[:2], hi[:2] - ext[:2]), lo[2]])
        elif kind == 1:  # floor-to-ceiling pillar
            ext = np.array([*rng.uniform(0.25, 0.5, 2), size[2]])
            b0 = np.array([*rng.uniform(lo[:2], hi[:2] - ext[:2]), lo[2]])
        else:  # a box against a wall, mid-height (a shelf, a picture frame)
            ext = rng.uniform([0.3, 0.3, 0.3], [1.5, 1.5, 0.8])
            axis = rng.integers(2)
            ext[axis] = rng.uniform(0.08, 0.25)
            b0 = rng.uniform(lo, hi - ext)
            b0[axis] = lo[axis] if rng.integers(2) == 0 else hi[axis] - ext[axis]
        if np.any(ext >= size):
            continue
        b1 = b0 + ext
        if kc is not None and kc.size:
            d = np.maximum(np.maximum(b0 - kc, kc - b1), 0.0)
            if np.min(np.linalg.norm(d, axis=1)) < clearance:
                continue
        if door_clear > 0.0:  # keep door openings (centres of the room sides) free
            c = 0.5 * (lo + hi)
            if (abs(0.5 * (b0[1] + b1[1]) - c[1]) < door_clear and (b0[0] - lo[0] < 0.8 or hi[0] - b1[0] < 0.8)) or \
               (abs(0.5 * (b0[0] + b1[0]) - c[0]) < door_clear and (b0[1] - lo[1] < 0.8 or hi[1] - b1[1] < 0.8)):
                continue
        wb.add(f"{prefix}box{placed}", b0, b1)
        placed += 1


_SHELL_FACES = {"wall_x0": 0, "wall_x1": 1, "wall_y0": 2, "wall_y1": 3, "floor": FLOOR, "ceiling": CEILING}


def _apply_low_texture(world: World, names: tuple[str, ...]) -> World:
    for name in names:
        if name in _SHELL_FACES:
            world = world.with_face("room", _SHELL_FACES[name], contrast=LOW_TEXTURE_CONTRAST, checker=0.0)
        else:
            world = world.with_face(name, None, contrast=LOW_TEXTURE_CONTRAST, checker=0.0)
    return world


PRESETS = ("room", "corridor", "floor", "stairs", "twin")
