"""The synthetic indoor world: a row of furnished rooms joined by doorways, as one labelled triangle mesh.

World axes: x along the row of rooms, y across, z up; metres. Room ``r`` spans
``x in [r * length, (r + 1) * length]``, ``y in [0, width]``, ``z in [0, height]``. Interior walls have a
doorway centred at ``y = width / 2``. Furniture stands along the long (south/north) walls and the two end walls,
leaving a free corridor in the middle of each room for the camera path (:mod:`.path`).

Every triangle carries a semantic class id (index into :data:`CLASS_NAMES`) and a material id (index into the
scene's texture stack). Objects never share vertices, so each vertex has exactly one class.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .textures import make_texture

CLASS_NAMES = [
    "wall", "floor", "ceiling", "door", "table", "chair", "sofa", "bed", "cabinet", "shelf", "lamp", "plant",
    "picture", "rug",
]
CLASS_ID = {n: i for i, n in enumerate(CLASS_NAMES)}

# Palette of base colours per material family (RGB 0..1); the generator jitters them per object.
_BASES = {
    "wall": [(0.85, 0.82, 0.75), (0.70, 0.78, 0.82), (0.82, 0.74, 0.68), (0.75, 0.80, 0.70)],
    "wood": [(0.55, 0.36, 0.20), (0.68, 0.50, 0.32), (0.40, 0.26, 0.16), (0.75, 0.60, 0.42)],
    "fabric": [(0.45, 0.20, 0.18), (0.20, 0.30, 0.48), (0.35, 0.45, 0.30), (0.60, 0.55, 0.45)],
    "tile": [(0.80, 0.80, 0.78), (0.55, 0.52, 0.50)],
    "metal": [(0.70, 0.70, 0.72), (0.30, 0.30, 0.32)],
    "leaf": [(0.20, 0.45, 0.15), (0.30, 0.50, 0.20)],
    "canvas": [(0.90, 0.88, 0.80), (0.25, 0.25, 0.30)],
    "rug": [(0.60, 0.15, 0.12), (0.15, 0.25, 0.45)],
}


@dataclass
class SceneLayout:
    """Sizes of the world (metres).

    ``twin``: every room is a copy of the first (same furniture, placement, materials and textures), and the
    camera walks the whole row (:mod:`.path`): the hardest case for false loop closures. Only the walls
    between rooms (doorways) and the end walls tell the rooms apart; the end-wall cabinets are left out.
    """

    rooms: int = 2
    length: float = 4.0
    width: float = 3.6
    height: float = 2.6
    wall_thickness: float = 0.12
    door_width: float = 1.2
    door_height: float = 2.1
    twin: bool = False
    #: how many of the furniture templates the rooms cycle through (2: today's default worlds; 3: every room
    #: of a 3-room row furnished differently)
    templates: int = 2
    #: furniture against the short walls too (beside every doorway and along the end walls), as a lived-in
    #: room has; off in today's default worlds
    short_walls: bool = False


@dataclass
class Scene:
    """A labelled triangle mesh with per-material textures.

    Attributes:
        vertices: ``float64 [V, 3]``.
        triangles: ``int64 [T, 3]``.
        tri_class: ``int32 [T]`` class id per triangle.
        tri_material: ``int32 [T]`` material id per triangle.
        tri_offset: ``float32 [T, 2]`` texture offset (metres) per triangle, so objects sharing a material differ.
        textures: ``float32 [M, n, n, 3]`` albedo per material.
        material_names: name per material.
        lights: ``float64 [R, 3]`` one ceiling light per room.
        layout: the sizes used.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    tri_class: np.ndarray
    tri_material: np.ndarray
    tri_offset: np.ndarray
    textures: np.ndarray
    material_names: list[str]
    lights: np.ndarray
    layout: SceneLayout
    objects: list[dict] = field(default_factory=list)

    @property
    def bounds(self) -> np.ndarray:
        """``[2, 3]`` inner extent of the rooms (min, max corner)."""
        lay = self.layout
        return np.array([[0.0, 0.0, 0.0], [lay.rooms * lay.length, lay.width, lay.height]])

    def vertex_class(self) -> np.ndarray:
        """``int32 [V]`` class of each vertex (unique because objects do not share vertices)."""
        out = np.full(len(self.vertices), -1, np.int32)
        out[self.triangles.reshape(-1)] = np.repeat(self.tri_class, 3)
        return out

    def vertex_colour(self) -> np.ndarray:
        """``uint8 [V, 3]`` mean albedo of each vertex's material (for viewing the mesh)."""
        mean = self.textures.mean(axis=(1, 2))
        out = np.zeros((len(self.vertices), 3))
        out[self.triangles.reshape(-1)] = np.repeat(mean[self.tri_material], 3, axis=0)
        return np.clip(np.rint(out * 255), 0, 255).astype(np.uint8)


class _Builder:
    """Accumulates primitives; each call appends its own vertices."""

    def __init__(self, rng: np.random.Generator, texels: int):
        self.rng = rng
        self.texels = texels
        self.v: list[np.ndarray] = []
        self.t: list[np.ndarray] = []
        self.cls: list[np.ndarray] = []
        self.mat: list[np.ndarray] = []
        self.off: list[np.ndarray] = []
        self.nv = 0
        self.textures: list[np.ndarray] = []
        self.mat_names: list[str] = []
        self.objects: list[dict] = []

    def material(self, kind: str, family: str, name: str) -> int:
        bases = _BASES[family]
        base = np.asarray(bases[int(self.rng.integers(len(bases)))]) * (0.9 + 0.2 * self.rng.random(3))
        self.textures.append(make_texture(kind, self.rng, np.clip(base, 0, 1), self.texels))
        self.mat_names.append(name)
        return len(self.textures) - 1

    def _add(self, verts: np.ndarray, tris: np.ndarray, cls: str, mat: int, off) -> None:
        self.v.append(np.asarray(verts, np.float64))
        self.t.append(np.asarray(tris, np.int64) + self.nv)
        n = len(tris)
        self.cls.append(np.full(n, CLASS_ID[cls], np.int32))
        self.mat.append(np.full(n, mat, np.int32))
        self.off.append(np.tile(np.asarray(off, np.float32), (n, 1)))
        self.nv += len(verts)

    def box(self, lo, hi, cls: str, mat: int, off=None) -> None:
        """Axis-aligned box ``lo..hi`` (12 triangles)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        if np.any(hi <= lo):
            raise ValueError(f"degenerate box {lo} {hi}")
        c = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
        faces = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
        tris = []
        for a, b, cc, d in faces:
            tris += [(a, b, cc), (a, cc, d)]
        self._add(c, np.array(tris), cls, mat, self._offset(off))

    def cylinder(self, cx, cy, r, z0, z1, cls: str, mat: int, segments: int = 16, r_top=None) -> None:
        """Closed vertical cylinder (or cone frustum with ``r_top``)."""
        r_top = r if r_top is None else r_top
        a = 2 * np.pi * np.arange(segments) / segments
        bottom = np.stack([cx + r * np.cos(a), cy + r * np.sin(a), np.full(segments, z0)], -1)
        top = np.stack([cx + r_top * np.cos(a), cy + r_top * np.sin(a), np.full(segments, z1)], -1)
        verts = np.concatenate([bottom, top, [[cx, cy, z0], [cx, cy, z1]]])
        tris = []
        for i in range(segments):
            j = (i + 1) % segments
            tris += [(i, j, segments + j), (i, segments + j, segments + i)]
            tris += [(2 * segments, j, i), (2 * segments + 1, segments + i, segments + j)]
        self._add(verts, np.array(tris), cls, mat, self._offset(None))

    def blob(self, c, r, cls: str, mat: int) -> None:
        """A lumpy sphere (icosphere, 320 faces, radius jittered) for foliage."""
        import open3d as o3d

        ico = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=6)
        v = np.asarray(ico.vertices)
        v = v * (r * (0.85 + 0.3 * self.rng.random((len(v), 1)))) + np.asarray(c)
        self._add(v, np.asarray(ico.triangles), cls, mat, self._offset(None))

    def _offset(self, off):
        return self.rng.random(2) * 4.0 if off is None else off

    def build(self, layout: SceneLayout) -> Scene:
        lights = []
        for r in range(layout.rooms):
            lights.append([(r + 0.5) * layout.length, layout.width / 2, layout.height - 0.25])
        return Scene(
            vertices=np.concatenate(self.v), triangles=np.concatenate(self.t), tri_class=np.concatenate(self.cls),
            tri_material=np.concatenate(self.mat), tri_offset=np.concatenate(self.off),
            textures=np.stack(self.textures), material_names=self.mat_names, lights=np.asarray(lights, float),
            layout=layout, objects=self.objects,
        )


class _WallFrame:
    """Local furniture coordinates against a wall: x along the wall, y away from it (into the room), z up."""

    def __init__(self, origin, along, inward):
        self.o = np.asarray(origin, float)
        self.a = np.asarray(along, float)
        self.n = np.asarray(inward, float)

    def point(self, x, y, z):
        return self.o + x * self.a + y * self.n + np.array([0.0, 0.0, z])

    def box(self, b: _Builder, x0, y0, z0, x1, y1, z1, cls, mat, off=None):
        p, q = self.point(x0, y0, z0), self.point(x1, y1, z1)
        b.box(np.minimum(p, q), np.maximum(p, q), cls, mat, off)

    def cylinder(self, b: _Builder, x, y, r, z0, z1, cls, mat, r_top=None):
        p = self.point(x, y, 0)
        b.cylinder(p[0], p[1], r, z0, z1, cls, mat, r_top=r_top)


# ----------------------------------------------------------------------------- furniture (local wall frame)
# Each builder fills x in [0, w], y in [0, depth] and returns nothing; widths/depths are in FURNITURE.
def _table(b, f, w, mats):
    m = mats["wood"]
    top = 0.74
    d = 0.8
    f.box(b, 0.05, 0.05, top - 0.04, w - 0.05, d, top, "table", m)
    for x, y in ((0.1, 0.1), (w - 0.15, 0.1), (0.1, d - 0.1), (w - 0.15, d - 0.1)):
        f.box(b, x, y, 0.0, x + 0.05, y + 0.05, top - 0.04, "table", m)


def _chair(b, f, x0, y0, mats, back_side: int):
    m, s = mats["wood2"], mats["fabric2"]
    w = 0.44
    f.box(b, x0, y0, 0.42, x0 + w, y0 + w, 0.47, "chair", s)
    for x, y in ((0, 0), (w - 0.04, 0), (0, w - 0.04), (w - 0.04, w - 0.04)):
        f.box(b, x0 + x, y0 + y, 0.0, x0 + x + 0.04, y0 + y + 0.04, 0.42, "chair", m)
    yb = y0 if back_side == 0 else y0 + w - 0.05
    f.box(b, x0, yb, 0.47, x0 + w, yb + 0.05, 0.92, "chair", m)


def _dining(b, f, w, mats):
    _table(b, f, w - 0.55, mats)
    _chair(b, f, w - 0.5, 0.2, mats, back_side=1)


def _sofa(b, f, w, mats):
    s = mats["fabric"]
    f.box(b, 0.0, 0.0, 0.0, w, 0.85, 0.42, "sofa", s)
    f.box(b, 0.0, 0.0, 0.42, w, 0.22, 0.85, "sofa", s)
    f.box(b, 0.0, 0.22, 0.42, 0.2, 0.85, 0.62, "sofa", s)
    f.box(b, w - 0.2, 0.22, 0.42, w, 0.85, 0.62, "sofa", s)


def _bed(b, f, w, mats):
    f.box(b, 0.0, 0.0, 0.0, w, 0.9, 0.30, "bed", mats["wood"])
    f.box(b, 0.05, 0.02, 0.30, w - 0.05, 0.88, 0.50, "bed", mats["fabric"])
    f.box(b, 0.0, 0.0, 0.0, 0.06, 0.9, 0.95, "bed", mats["wood"])  # headboard
    f.box(b, 0.1, 0.15, 0.50, 0.5, 0.75, 0.62, "bed", mats["fabric2"])  # pillow


def _cabinet(b, f, w, mats):
    m = mats["wood2"]
    h = 0.95
    f.box(b, 0.0, 0.0, 0.0, w, 0.5, h, "cabinet", m)
    for k in range(2):
        x = w * (0.25 + 0.5 * k)
        f.box(b, x - 0.08, 0.5, h - 0.2, x + 0.08, 0.53, h - 0.17, "cabinet", mats["metal"])


def _shelf(b, f, w, mats):
    m = mats["wood"]
    h, d = 1.8, 0.35
    f.box(b, 0.0, 0.0, 0.0, w, 0.03, h, "shelf", m)
    f.box(b, 0.0, 0.0, 0.0, 0.03, d, h, "shelf", m)
    f.box(b, w - 0.03, 0.0, 0.0, w, d, h, "shelf", m)
    for k in range(5):
        z = 0.05 + k * (h - 0.1) / 4
        f.box(b, 0.03, 0.03, z, w - 0.03, d, z + 0.03, "shelf", m)
        if k < 4:  # a few books per board: small boxes of varied height
            x = 0.06
            while x < w - 0.15:
                bw = 0.03 + 0.05 * b.rng.random()
                bh = 0.15 + 0.15 * b.rng.random()
                f.box(b, x, 0.05, z + 0.03, x + bw, d - 0.05, z + 0.03 + bh, "shelf", mats["book"])
                x += bw + 0.01 + 0.1 * (b.rng.random() < 0.15)


def _lamp(b, f, w, mats):
    c = w / 2
    f.cylinder(b, c, 0.25, 0.16, 0.0, 0.03, "lamp", mats["metal"])
    f.cylinder(b, c, 0.25, 0.018, 0.03, 1.45, "lamp", mats["metal"])
    f.cylinder(b, c, 0.25, 0.22, 1.45, 1.75, "lamp", mats["shade"], r_top=0.14)


def _plant(b, f, w, mats):
    c = w / 2
    f.cylinder(b, c, 0.25, 0.14, 0.0, 0.32, "plant", mats["pot"], r_top=0.18)
    p = f.point(c, 0.25, 0.0)
    b.blob([p[0], p[1], 0.62], 0.28, "plant", mats["leaf"])
    b.blob([p[0] + 0.1, p[1] - 0.05, 0.88], 0.18, "plant", mats["leaf"])


FURNITURE = {  # name: (builder, width along the wall, depth into the room)
    "dining": (_dining, 1.75, 0.85),
    "sofa": (_sofa, 1.8, 0.85),
    "bed": (_bed, 1.9, 0.9),
    "cabinet": (_cabinet, 0.9, 0.53),
    "shelf": (_shelf, 1.0, 0.35),
    "lamp": (_lamp, 0.5, 0.5),
    "plant": (_plant, 0.5, 0.5),
}
# What stands along the two long walls, per room template (alternating between rooms).
_TEMPLATES = [
    (["sofa", "lamp", "plant"], ["dining", "shelf"]),
    (["bed", "lamp", "cabinet"], ["shelf", "cabinet", "plant"]),
    (["dining", "plant", "lamp"], ["cabinet", "shelf", "shelf"]),
]


def _room_materials(b: _Builder) -> dict:
    return {
        "wall": b.material("plaster", "wall", "wall"),
        "wood": b.material("wood", "wood", "wood"),
        "wood2": b.material("wood", "wood", "wood2"),
        "fabric": b.material("fabric", "fabric", "fabric"),
        "fabric2": b.material("stripes", "fabric", "fabric2"),
        "metal": b.material("metal", "metal", "metal"),
        "shade": b.material("fabric", "canvas", "shade"),
        "pot": b.material("tiles", "tile", "pot"),
        "leaf": b.material("foliage", "leaf", "leaf"),
        "book": b.material("stripes", "fabric", "books"),
        "canvas": b.material("painting", "canvas", "painting"),
        "rug": b.material("rug", "rug", "rug"),
        "door": b.material("planks", "wood", "door"),
    }


def _place_along(b: _Builder, frame: _WallFrame, wall_len: float, items: list[str], mats: dict, room: int):
    """Spread ``items`` along a wall of length ``wall_len`` with random gaps."""
    widths = [FURNITURE[n][1] for n in items]
    free = wall_len - 0.3 - sum(widths)
    if free < 0:
        raise ValueError(f"furniture {items} does not fit a {wall_len:.2f} m wall")
    gaps = b.rng.random(len(items) + 1)
    gaps = gaps / gaps.sum() * free
    x = 0.15 + gaps[0]
    for k, name in enumerate(items):
        builder, w, d = FURNITURE[name]
        sub = _WallFrame(frame.point(x, 0.0, 0.0), frame.a, frame.n)
        builder(b, sub, w, mats)
        b.objects.append({"room": room, "type": name, "wall_offset": round(float(x), 4)})
        x += w + gaps[k + 1]


def build_scene(seed: int, layout: SceneLayout | None = None, texels: int = 256) -> Scene:
    """Build the world for ``seed``.

    Args:
        seed: every random choice (furniture order and gaps, colours, textures) follows from it.
        layout: sizes; default 2 rooms of 4.0 x 3.6 x 2.6 m.
        texels: texture resolution per metre.

    Returns:
        The :class:`Scene`.
    """
    lay = layout or SceneLayout()
    if lay.rooms < 1:
        raise ValueError("need at least one room")
    if not 1 <= lay.templates <= len(_TEMPLATES):
        raise ValueError(f"templates must be in [1, {len(_TEMPLATES)}], got {lay.templates}")
    rng = np.random.default_rng(seed)
    b = _Builder(rng, texels)
    L, W, H, th = lay.length, lay.width, lay.height, lay.wall_thickness
    X = lay.rooms * L
    floor_m = b.material("planks", "wood", "floor")
    ceil_m = b.material("plaster", "wall", "ceiling")
    b.box([-th, -th, -th], [X + th, W + th, 0.0], "floor", floor_m)
    b.box([-th, -th, H], [X + th, W + th, H + th], "ceiling", ceil_m)
    cy, dw = W / 2, lay.door_width
    twin_mats = _room_materials(b) if lay.twin else None
    for r in range(lay.rooms):
        if lay.twin:  # the same draws in every room: same furniture order, gaps, texture offsets
            rng = np.random.default_rng([seed, 1])
            b.rng = rng
        mats = twin_mats if lay.twin else _room_materials(b)
        x0 = r * L
        # south (y=0) and north (y=W) walls, and the west wall of the first room
        b.box([x0, -th, 0.0], [x0 + L, 0.0, H], "wall", mats["wall"])
        b.box([x0, W, 0.0], [x0 + L, W + th, H], "wall", mats["wall"])
        if r == 0:
            b.box([-th, -th, 0.0], [0.0, W + th, H], "wall", mats["wall"])
        if r == lay.rooms - 1:
            b.box([X, -th, 0.0], [X + th, W + th, H], "wall", mats["wall"])
        else:  # interior wall with a doorway and its frame
            xw = x0 + L
            b.box([xw - th / 2, 0.0, 0.0], [xw + th / 2, cy - dw / 2, H], "wall", mats["wall"])
            b.box([xw - th / 2, cy + dw / 2, 0.0], [xw + th / 2, W, H], "wall", mats["wall"])
            b.box([xw - th / 2, cy - dw / 2, lay.door_height], [xw + th / 2, cy + dw / 2, H], "wall", mats["wall"])
            j, e, dh = 0.06, 0.02, lay.door_height  # door frame: two jambs and a head, proud of the wall
            xa, xb = xw - th / 2 - e, xw + th / 2 + e
            b.box([xa, cy - dw / 2, 0.0], [xb, cy - dw / 2 + j, dh], "door", mats["door"])
            b.box([xa, cy + dw / 2 - j, 0.0], [xb, cy + dw / 2, dh], "door", mats["door"])
            b.box([xa, cy - dw / 2, dh - j], [xb, cy + dw / 2, dh], "door", mats["door"])
        if lay.twin:  # the walls above draw differently per room (end wall, doorway): start over
            rng = np.random.default_rng([seed, 2])
            b.rng = rng
        # furniture along the long walls (template alternates by room; order and gaps are random)
        south, north = _TEMPLATES[0 if lay.twin else r % min(lay.templates, len(_TEMPLATES))]
        south, north = list(rng.permutation(south)), list(rng.permutation(north))
        _place_along(b, _WallFrame([x0, 0.0, 0.0], [1, 0, 0], [0, 1, 0]), L, south, mats, r)
        _place_along(b, _WallFrame([x0 + L, W, 0.0], [-1, 0, 0], [0, -1, 0]), L, north, mats, r)
        # a closed door on an outer long wall, a picture on the other, a rug in the corridor
        dx = x0 + 0.5 + (L - 2.0) * rng.random()
        side = int(rng.integers(2))
        y_in = 0.0 if side == 0 else W
        s = 1 if side == 0 else -1
        px = x0 + 0.6 + (L - 2.0) * rng.random()
        # The door is a slab 3 cm proud of the wall; where furniture stands in front of it, it is hidden.
        b.box([dx, min(y_in, y_in + s * 0.03), 0.0], [dx + 0.9, max(y_in, y_in + s * 0.03), 2.05], "door", mats["door"])
        py = W if side == 0 else 0.0
        b.box([px, min(py, py - s * 0.02), 1.35], [px + 0.9, max(py, py - s * 0.02), 2.0], "picture", mats["canvas"])
        b.box([x0 + 0.8, cy - 0.7, 0.0], [x0 + L - 0.8, cy + 0.7, 0.008], "rug", mats["rug"])
        # end-wall pieces where no doorway is: a cabinet or shelf in the middle, plant beside it
        if (r == 0 or r == lay.rooms - 1) and not lay.twin:
            if r == 0:
                fr = _WallFrame([0.0, cy - 0.8, 0.0], [0, 1, 0], [1, 0, 0])
            else:
                fr = _WallFrame([X, cy + 0.8, 0.0], [0, -1, 0], [-1, 0, 0])
            _place_along(b, fr, 1.6, [str(rng.choice(["cabinet", "shelf"]))], mats, r)
        if lay.short_walls:
            _furnish_short_walls(b, lay, r, mats, np.random.default_rng([seed, 4, 0 if lay.twin else r]))
    return b.build(lay)


def _furnish_short_walls(b: _Builder, lay: SceneLayout, r: int, mats: dict, rng: np.random.Generator) -> None:
    """One piece (cabinet, shelf, plant or lamp) on each stretch of room ``r``'s two short walls beside its
    doorways (interior walls) or beside the end-wall piece (end walls)."""
    L, W, th, cy = lay.length, lay.width, lay.wall_thickness, lay.width / 2
    x0 = r * L
    half = lay.door_width / 2
    for east in (False, True):
        interior = (r > 0) if not east else (r < lay.rooms - 1)
        x = (x0 + L - (th / 2 if interior else 0.0)) if east else (x0 + (th / 2 if interior else 0.0))
        # beside the doorway, or beside the end wall's middle piece; twin rooms leave the end wall's middle bare
        # as wide as a doorway, so every room gets the same stretches and the same pieces
        gap = half if (interior or lay.twin) else 0.8
        for lo, hi in ((0.0, cy - gap), (cy + gap, W)):
            length = hi - lo
            fits = [n for n in ("cabinet", "shelf", "plant", "lamp") if FURNITURE[n][1] + 0.3 <= length]
            if not fits:
                continue
            item = str(rng.choice(fits))
            # along the wall with the room on the left: west walls run +y facing +x, east walls -y facing -x
            fr = (_WallFrame([x, hi, 0.0], [0, -1, 0], [-1, 0, 0]) if east
                  else _WallFrame([x, lo, 0.0], [0, 1, 0], [1, 0, 0]))
            _place_along(b, fr, length, [item], mats, r)
