"""Triangle rasterization as warp kernels: one source for CPU and CUDA, no torch.

The pipeline (driven from ``deepim_warp.render``):

1. ``raster_triangles_kernel``, one thread per (view, object slot, triangle). Vertices arrive already
   projected: ``(x, y)`` in pixels (OpenCV, pixel centres at integer coordinates) and ``z`` the camera depth
   in metres. A thread snaps its triangle to fixed point, tests every pixel centre of its bounding box with
   exact integer edge functions and writes ``key = depth_q << 32 | id`` into the view's z-buffer with a
   64-bit ``atomic_min``. ``id = slot * faces_per_slot + face``, so equal depths resolve to the lower id and
   every run gives the same image (deterministic). A triangle whose box covers more than
   ``RasterParams.large_pixels`` pixels (``LARGE_TRI_PIXELS`` by default) is not looped over by its own
   thread: it is appended to a queue.
2. ``raster_large_kernel`` splits each queued triangle's box into ``TILE x TILE`` pixel tiles and spreads
   the tiles over ``spread`` threads, so a few huge triangles (a box close to the camera) do not leave one
   thread looping over a whole image while the others idle. A box of fewer ``TILE`` tiles than ``spread``
   (a triangle a little over the threshold, the common case in a crop the object fills) is split into
   ``FINE_TILE x FINE_TILE`` tiles instead, so that more of the item's threads get pixels to test. A fixed
   grid of ``groups x spread`` threads walks the queue (group g takes items g, g + groups, ...), so the launch
   does not grow with the queue's capacity; a tile that one edge of the triangle leaves wholly outside is
   skipped before its pixels are tested (long thin triangles, whose boxes are mostly empty, cost about their
   area).
3. ``resolve_kernel`` turns the z-buffer into per-pixel slot and face indices (-1 where empty).

Coverage rules, for every triangle:

- Fill rule: pixel centre ``p`` is inside when all three edge functions are positive, or zero on an edge
  that "owns" its boundary (``dy > 0`` or ``dy == 0 and dx < 0`` for the edge direction after orienting the
  triangle counter-clockwise in fixed point). Edge functions are exact 64-bit integers on coordinates
  snapped to 1/``SUBPIXEL`` pixel, so two triangles sharing an edge cover each pixel of it exactly once and
  a closed mesh has no cracks.
- Near plane: a triangle with any vertex closer than ``near`` (or beyond ``far``) is culled whole, never
  clipped, so nothing behind the camera smears across the image. Objects cut by the near plane show holes
  there; DeepIM's objects sit in front of the camera.
- Guard band: a triangle with a vertex projecting further than ``GUARD_PX`` pixels from the image origin
  is culled (its fixed-point products would overflow); with a 600 px focal length that needs a vertex
  more than 109 times further off-axis than in front of the camera, far outside any view.
- Back faces are kept unless ``cull_back`` is 1: then a triangle whose outward normal (counter-clockwise
  vertex order, as trimesh and BOP models use) points away from the camera is dropped.

Depth in the key is quantised to ``2**-DEPTH_BITS`` metres (about 0.24 micrometre), enough to order
surfaces; ``deepim_warp.render`` recomputes exact, differentiable depth from the barycentrics.
"""

import warp as wp

SUBPIXEL = 4096  # fixed-point steps per pixel (12 bits of sub-pixel precision)
GUARD_PX = 65536.0  # 2**16 px: with 12 sub-pixel bits, fixed-point edge products stay below 2**63
DEPTH_BITS = 22  # depth quantisation for the z-buffer key: 2**-22 m steps, so depths below 512 m fit
LARGE_TRI_PIXELS = 256  # boxes bigger than this go to the tile queue
TILE = 8  # tile side (pixels) for queued large triangles
FINE_TILE = 4  # tile side for a queued triangle whose box has fewer TILE tiles than the item has threads
EMPTY_KEY = 0x7FFFFFFFFFFFFFFF  # z-buffer value of an empty pixel

_SUB = wp.constant(wp.int64(SUBPIXEL))
# The empty key as an int64 constant: written wp.int64(EMPTY_KEY) in a kernel, warp (1.20) first declares the
# Python int as an int32 constant, which the CPU compiler warns about on every first compile.
_EMPTY = wp.constant(wp.int64(EMPTY_KEY))
_GUARD = wp.constant(GUARD_PX)
_DEPTH_SCALE = wp.constant(float(2**DEPTH_BITS))
_TILE = wp.constant(TILE)
_FINE_TILE = wp.constant(FINE_TILE)
_ID_MASK = wp.constant(wp.int64(0xFFFFFFFF))


@wp.struct
class RasterParams:
    """What every rasterization kernel needs to know of the launch: output size, depth range, culling."""

    faces_per_slot: int  # Fmax: triangle id = slot * faces_per_slot + face
    width: int
    height: int
    near: float
    far: float
    cull_back: int
    large_pixels: int  # a triangle whose pixel box is larger goes to the large-triangle queue


@wp.struct
class TriSetup:
    """A triangle snapped to fixed point, oriented counter-clockwise (positive area), with its pixel box."""

    valid: int
    x0: wp.int64
    y0: wp.int64
    x1: wp.int64
    y1: wp.int64
    x2: wp.int64
    y2: wp.int64
    area: wp.int64
    z0: float
    z1: float
    z2: float
    umin: int
    umax: int
    vmin: int
    vmax: int


@wp.func
def snap(c: float) -> wp.int64:
    """Fixed-point coordinate: round to the nearest 1/SUBPIXEL pixel."""
    return wp.int64(wp.floor(c * float(SUBPIXEL) + 0.5))


@wp.func
def setup_triangle(p0: wp.vec3, p1: wp.vec3, p2: wp.vec3, rp: RasterParams) -> TriSetup:
    """Snap, orient and bound one projected triangle; ``valid`` is 0 when it covers nothing."""
    t = TriSetup()
    t.valid = 0
    if wp.min(wp.min(p0[2], p1[2]), p2[2]) < rp.near or wp.max(wp.max(p0[2], p1[2]), p2[2]) > rp.far:
        return t
    lim = wp.max(
        wp.max(wp.max(wp.abs(p0[0]), wp.abs(p1[0])), wp.abs(p2[0])),
        wp.max(wp.max(wp.abs(p0[1]), wp.abs(p1[1])), wp.abs(p2[1])),
    )
    if not (lim < _GUARD):  # also rejects NaN
        return t
    x0 = snap(p0[0])
    y0 = snap(p0[1])
    x1 = snap(p1[0])
    y1 = snap(p1[1])
    x2 = snap(p2[0])
    y2 = snap(p2[1])
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    if area == wp.int64(0):
        return t
    z1 = p1[2]
    z2 = p2[2]
    if area < wp.int64(0):
        # Negative area in the y-down image: a counter-clockwise (outward) face seen from the front.
        # Swap v1/v2 so the edge functions below are positive inside.
        xt = x1
        yt = y1
        x1 = x2
        y1 = y2
        x2 = xt
        y2 = yt
        z1 = p2[2]
        z2 = p1[2]
        area = -area
    elif rp.cull_back != 0:
        return t
    xmin = wp.min(wp.min(x0, x1), x2)
    xmax = wp.max(wp.max(x0, x1), x2)
    ymin = wp.min(wp.min(y0, y1), y2)
    ymax = wp.max(wp.max(y0, y1), y2)
    if xmax < wp.int64(0) or ymax < wp.int64(0):
        return t
    umin = 0
    if xmin > wp.int64(0):
        umin = int((xmin + _SUB - wp.int64(1)) // _SUB)
    vmin = 0
    if ymin > wp.int64(0):
        vmin = int((ymin + _SUB - wp.int64(1)) // _SUB)
    umax = wp.min(int(xmax // _SUB), rp.width - 1)
    vmax = wp.min(int(ymax // _SUB), rp.height - 1)
    if umin > umax or vmin > vmax:
        return t
    t.valid = 1
    t.x0 = x0
    t.y0 = y0
    t.x1 = x1
    t.y1 = y1
    t.x2 = x2
    t.y2 = y2
    t.area = area
    t.z0 = p0[2]
    t.z1 = z1
    t.z2 = z2
    t.umin = umin
    t.umax = umax
    t.vmin = vmin
    t.vmax = vmax
    return t


@wp.func
def owns_edge(xa: wp.int64, ya: wp.int64, xb: wp.int64, yb: wp.int64) -> wp.int64:
    """1 if pixel centres exactly on edge a->b belong to this triangle (the tie rule), else 0."""
    dx = xb - xa
    dy = yb - ya
    if dy > wp.int64(0) or (dy == wp.int64(0) and dx < wp.int64(0)):
        return wp.int64(1)
    return wp.int64(0)


@wp.func
def raster_box(
    t: TriSetup,
    b: int,
    tri_id: wp.int64,
    u0: int,
    u1: int,
    v0: int,
    v1: int,
    zbuf: wp.array3d(dtype=wp.int64),
):
    """Test pixel centres (u0..u1, v0..v1) against triangle ``t`` and depth-test the covered ones."""
    # Edge a->b: E(p) = (xb - xa) * (py - ya) - (yb - ya) * (px - xa); E > 0 inside (counter-clockwise).
    # Owned edges accept E == 0: test E + own > 0 on integers.
    own12 = owns_edge(t.x1, t.y1, t.x2, t.y2)
    own20 = owns_edge(t.x2, t.y2, t.x0, t.y0)
    own01 = owns_edge(t.x0, t.y0, t.x1, t.y1)
    step12 = -(t.y2 - t.y1) * _SUB
    step20 = -(t.y0 - t.y2) * _SUB
    step01 = -(t.y1 - t.y0) * _SUB
    inv_area = 1.0 / float(t.area)
    iz0 = 1.0 / t.z0
    iz1 = 1.0 / t.z1
    iz2 = 1.0 / t.z2
    for v in range(v0, v1 + 1):
        py = wp.int64(v) * _SUB
        px = wp.int64(u0) * _SUB
        e12 = (t.x2 - t.x1) * (py - t.y1) - (t.y2 - t.y1) * (px - t.x1)
        e20 = (t.x0 - t.x2) * (py - t.y2) - (t.y0 - t.y2) * (px - t.x2)
        e01 = (t.x1 - t.x0) * (py - t.y0) - (t.y1 - t.y0) * (px - t.x0)
        for u in range(u0, u1 + 1):
            if e12 + own12 > wp.int64(0) and e20 + own20 > wp.int64(0) and e01 + own01 > wp.int64(0):
                l0 = float(e12) * inv_area
                l1 = float(e20) * inv_area
                l2 = float(e01) * inv_area
                z = 1.0 / (l0 * iz0 + l1 * iz1 + l2 * iz2)
                key = (wp.int64(z * _DEPTH_SCALE) << wp.int64(32)) | tri_id
                if key < zbuf[b, v, u]:
                    wp.atomic_min(zbuf, b, v, u, key)
            e12 = e12 + step12
            e20 = e20 + step20
            e01 = e01 + step01


@wp.func
def load_triangle(
    verts: wp.array3d(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.vec3i),
    b: int,
    s: int,
    m: int,
    f: int,
    rp: RasterParams,
) -> TriSetup:
    """Fetch face ``f`` of mesh ``m`` as seen in view ``b``, slot ``s``, and set it up."""
    tri = faces[m, f]
    return setup_triangle(verts[b, s, tri[0]], verts[b, s, tri[1]], verts[b, s, tri[2]], rp)


@wp.kernel
def raster_triangles_kernel(
    verts: wp.array3d(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.vec3i),
    face_count: wp.array(dtype=wp.int32),
    slot_mesh: wp.array2d(dtype=wp.int32),
    rp: RasterParams,
    zbuf: wp.array3d(dtype=wp.int64),
    queue: wp.array(dtype=wp.vec3i),
    queue_count: wp.array(dtype=wp.int32),
):
    """One thread per (view b, slot s, face f): small triangles are rasterized here, large ones queued.

    verts: (B, N, Vmax) projected vertices (x px, y px, z m) of the mesh in each slot.
    faces: (M, Fmax) vertex indices per mesh; face_count (M,) valid faces per mesh.
    slot_mesh: (B, N) mesh index drawn in each slot, -1 for an empty slot.
    zbuf: (B, H, W) keys, EMPTY_KEY where nothing was drawn. queue/queue_count: large-triangle queue.
    """
    b, s, f = wp.tid()
    m = slot_mesh[b, s]
    if m < 0:
        return
    if f >= face_count[m]:
        return
    t = load_triangle(verts, faces, b, s, m, f, rp)
    if t.valid == 0:
        return
    tri_id = wp.int64(s * rp.faces_per_slot + f)
    npix = (t.umax - t.umin + 1) * (t.vmax - t.vmin + 1)
    if npix > rp.large_pixels:
        slot = wp.atomic_add(queue_count, 0, 1)
        if slot < queue.shape[0]:
            queue[slot] = wp.vec3i(b, s, f)
            return
    raster_box(t, b, tri_id, t.umin, t.umax, t.vmin, t.vmax, zbuf)


@wp.func
def edge_misses_tile(xa: wp.int64, ya: wp.int64, xb: wp.int64, yb: wp.int64, own: wp.int64,
                     pu0: wp.int64, pu1: wp.int64, pv0: wp.int64, pv1: wp.int64) -> int:
    """1 if edge a->b has every pixel centre of the tile with corners (pu0..pu1, pv0..pv1) (fixed point)
    outside: the edge function is linear, so its largest value over the tile is at a corner."""
    dx = xb - xa
    dy = yb - ya
    e = wp.max(wp.max(dx * (pv0 - ya) - dy * (pu0 - xa), dx * (pv0 - ya) - dy * (pu1 - xa)),
               wp.max(dx * (pv1 - ya) - dy * (pu0 - xa), dx * (pv1 - ya) - dy * (pu1 - xa)))
    if e + own > wp.int64(0):
        return 0
    return 1


@wp.func
def tile_outside(t: TriSetup, u0: int, u1: int, v0: int, v1: int) -> int:
    """1 if one edge of ``t`` leaves every pixel centre of the tile (u0..u1, v0..v1) outside (conservative:
    0 does not promise a covered pixel)."""
    pu0 = wp.int64(u0) * _SUB
    pu1 = wp.int64(u1) * _SUB
    pv0 = wp.int64(v0) * _SUB
    pv1 = wp.int64(v1) * _SUB
    if edge_misses_tile(t.x1, t.y1, t.x2, t.y2, owns_edge(t.x1, t.y1, t.x2, t.y2), pu0, pu1, pv0, pv1) == 1:
        return 1
    if edge_misses_tile(t.x2, t.y2, t.x0, t.y0, owns_edge(t.x2, t.y2, t.x0, t.y0), pu0, pu1, pv0, pv1) == 1:
        return 1
    return edge_misses_tile(t.x0, t.y0, t.x1, t.y1, owns_edge(t.x0, t.y0, t.x1, t.y1), pu0, pu1, pv0, pv1)


@wp.kernel
def raster_large_kernel(
    verts: wp.array3d(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.vec3i),
    slot_mesh: wp.array2d(dtype=wp.int32),
    rp: RasterParams,
    queue: wp.array(dtype=wp.vec3i),
    queue_count: wp.array(dtype=wp.int32),
    groups: int,
    spread: int,
    fine: int,
    zbuf: wp.array3d(dtype=wp.int64),
):
    """Thread (g, k) rasterizes tiles k, k + spread, ... of queued large triangles g, g + groups, ...; with
    ``fine`` 1, a triangle whose box has fewer ``TILE`` tiles than ``spread`` is tiled by ``FINE_TILE``."""
    g, k = wp.tid()
    n = wp.min(queue_count[0], queue.shape[0])
    for q in range(g, n, groups):
        item = queue[q]
        b = item[0]
        s = item[1]
        f = item[2]
        t = load_triangle(verts, faces, b, s, slot_mesh[b, s], f, rp)
        tri_id = wp.int64(s * rp.faces_per_slot + f)
        side = _TILE
        ntx = (t.umax - t.umin) // side + 1
        nty = (t.vmax - t.vmin) // side + 1
        if fine != 0 and ntx * nty < spread:
            side = _FINE_TILE
            ntx = (t.umax - t.umin) // side + 1
            nty = (t.vmax - t.vmin) // side + 1
        for tile in range(k, ntx * nty, spread):
            u0 = t.umin + (tile % ntx) * side
            v0 = t.vmin + (tile // ntx) * side
            u1 = wp.min(u0 + side - 1, t.umax)
            v1 = wp.min(v0 + side - 1, t.vmax)
            if tile_outside(t, u0, u1, v0, v1) == 0:
                raster_box(t, b, tri_id, u0, u1, v0, v1, zbuf)


@wp.kernel
def resolve_kernel(
    zbuf: wp.array3d(dtype=wp.int64),
    faces_per_slot: int,
    slot_out: wp.array3d(dtype=wp.int32),
    face_out: wp.array3d(dtype=wp.int32),
):
    """Per pixel: the slot and face index of the nearest triangle, or -1 for both where empty."""
    b, v, u = wp.tid()
    key = zbuf[b, v, u]
    if key == _EMPTY:
        slot_out[b, v, u] = -1
        face_out[b, v, u] = -1
        return
    tri = int(key & _ID_MASK)
    slot_out[b, v, u] = tri // faces_per_slot
    face_out[b, v, u] = tri % faces_per_slot
