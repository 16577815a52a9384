"""Fused resolve + interpolate + shade, one thread per pixel (no torch; no gradient).

The same arithmetic as the differentiable torch path of ``deepim_warp.render`` (perspective-correct
barycentrics from the projected vertices, corner normals, vertex colour or bilinear texture albedo,
ambient + Lambert + Blinn-Phong, two-sided), done in one pass over the z-buffer. ``render()`` uses it when no
input needs a gradient (training data, refinement), where it replaces a dozen per-pixel torch gathers.

Textures of all meshes are packed into one flat ``atlas`` of RGB texels; ``tex_info[m] = (offset, width,
height)`` locates mesh m's texture (width 0: no texture). Sampling matches ``torch.grid_sample`` with
``align_corners=False`` and ``padding_mode="border"`` after wrapping UVs into [0, 1).
"""

import warp as wp
from deepim_warp.kernels.raster import _EMPTY

_ID_MASK = wp.constant(wp.int64(0xFFFFFFFF))


@wp.func
def texel(atlas: wp.array(dtype=wp.vec3), offset: int, w: int, h: int, x: int, y: int) -> wp.vec3:
    """Texel (x, y) of a texture, coordinates clamped to the border."""
    xc = wp.clamp(x, 0, w - 1)
    yc = wp.clamp(y, 0, h - 1)
    return atlas[offset + yc * w + xc]


@wp.func
def sample_texture(atlas: wp.array(dtype=wp.vec3), info: wp.vec3i, uv: wp.vec2) -> wp.vec3:
    """Bilinear texture lookup; u right, v up; UVs wrap (repeat), texel coordinates clamp."""
    w = info[1]
    h = info[2]
    u = uv[0] - wp.floor(uv[0])
    v = uv[1] - wp.floor(uv[1])
    x = wp.clamp(u * float(w) - 0.5, 0.0, float(w - 1))
    y = wp.clamp((1.0 - v) * float(h) - 0.5, 0.0, float(h - 1))
    x0 = int(wp.floor(x))
    y0 = int(wp.floor(y))
    fx = x - float(x0)
    fy = y - float(y0)
    c00 = texel(atlas, info[0], w, h, x0, y0)
    c10 = texel(atlas, info[0], w, h, x0 + 1, y0)
    c01 = texel(atlas, info[0], w, h, x0, y0 + 1)
    c11 = texel(atlas, info[0], w, h, x0 + 1, y0 + 1)
    return (c00 * (1.0 - fx) + c10 * fx) * (1.0 - fy) + (c01 * (1.0 - fx) + c11 * fx) * fy


@wp.kernel
def shade_kernel(
    zbuf: wp.array3d(dtype=wp.int64),
    faces_per_slot: int,
    slot_mesh: wp.array2d(dtype=wp.int32),
    faces: wp.array2d(dtype=wp.vec3i),
    verts_pix: wp.array3d(dtype=wp.vec3),
    verts_cam: wp.array3d(dtype=wp.vec3),
    rot: wp.array2d(dtype=wp.mat33),
    albedo: wp.array2d(dtype=wp.vec3),
    uvs: wp.array2d(dtype=wp.vec2),
    normals: wp.array2d(dtype=wp.vec3),
    tex_info: wp.array(dtype=wp.vec3i),
    atlas: wp.array(dtype=wp.vec3),
    light_dir: wp.array(dtype=wp.vec3),
    light_coef: wp.array(dtype=wp.vec3),
    light_color: wp.array(dtype=wp.vec3),
    shininess: float,
    shading: int,
    want_bary: int,
    rgb: wp.array4d(dtype=float),
    depth: wp.array3d(dtype=float),
    bary_out: wp.array4d(dtype=float),
    slot_out: wp.array3d(dtype=wp.int32),
    face_out: wp.array3d(dtype=wp.int32),
):
    """Pixel (b, v, u): visible slot/face, barycentrics, depth and shaded colour.

    Shapes: zbuf (B, H, W); slot_mesh (B, N); faces (M, Fmax); verts_pix / verts_cam (B, N, Vmax) projected
    (x px, y px, z m) and camera-frame vertices; rot (B, N) object-to-camera rotations; albedo (M, Vmax);
    uvs (M, Vmax); normals (M, Fmax * 3) corner normals; tex_info (M,); light_dir / light_color (B,);
    light_coef (B,) = (ambient, diffuse, specular). Outputs: rgb (B, 3, H, W) in [0, 1], depth (B, H, W)
    metres (0 empty), bary_out (B, 3, H, W) (unwritten, of any shape, where want_bary is 0), slot_out /
    face_out (B, H, W) (-1 empty).
    """
    b, v, u = wp.tid()
    key = zbuf[b, v, u]
    if key == _EMPTY:
        slot_out[b, v, u] = -1
        face_out[b, v, u] = -1
        depth[b, v, u] = 0.0
        for c in range(3):
            rgb[b, c, v, u] = 0.0
            if want_bary != 0:
                bary_out[b, c, v, u] = 0.0
        return
    tri = int(key & _ID_MASK)
    s = tri // faces_per_slot
    f = tri % faces_per_slot
    slot_out[b, v, u] = s
    face_out[b, v, u] = f
    m = slot_mesh[b, s]
    idx = faces[m, f]
    p0 = verts_pix[b, s, idx[0]]
    p1 = verts_pix[b, s, idx[1]]
    p2 = verts_pix[b, s, idx[2]]
    px = float(u)
    py = float(v)
    e0 = (p1[0] - px) * (p2[1] - py) - (p2[0] - px) * (p1[1] - py)
    e1 = (p2[0] - px) * (p0[1] - py) - (p0[0] - px) * (p2[1] - py)
    e2 = (p0[0] - px) * (p1[1] - py) - (p1[0] - px) * (p0[1] - py)
    w0 = e0 / p0[2]
    w1 = e1 / p1[2]
    w2 = e2 / p2[2]
    inv = 1.0 / (w0 + w1 + w2)
    b0 = w0 * inv
    b1 = w1 * inv
    b2 = w2 * inv
    if want_bary != 0:
        bary_out[b, 0, v, u] = b0
        bary_out[b, 1, v, u] = b1
        bary_out[b, 2, v, u] = b2
    pos = verts_cam[b, s, idx[0]] * b0 + verts_cam[b, s, idx[1]] * b1 + verts_cam[b, s, idx[2]] * b2
    depth[b, v, u] = pos[2]
    color = albedo[m, idx[0]] * b0 + albedo[m, idx[1]] * b1 + albedo[m, idx[2]] * b2
    info = tex_info[m]
    if info[1] > 0:
        uv = uvs[m, idx[0]] * b0 + uvs[m, idx[1]] * b1 + uvs[m, idx[2]] * b2
        color = wp.cw_mul(color, sample_texture(atlas, info, uv))
    if shading != 0:
        n_obj = normals[m, f * 3 + 0] * b0 + normals[m, f * 3 + 1] * b1 + normals[m, f * 3 + 2] * b2
        n = wp.normalize(rot[b, s] * wp.normalize(n_obj))
        view = wp.normalize(-pos)
        if wp.dot(n, view) < 0.0:
            n = -n
        L = light_dir[b]
        coef = light_coef[b]
        diffuse = wp.max(wp.dot(n, L), 0.0)
        h = wp.normalize(L + view)
        spec = wp.pow(wp.max(wp.dot(n, h), 0.0), shininess)
        lc = light_color[b]
        shade = coef[0] + coef[1] * diffuse
        color = wp.cw_mul(color * shade + wp.vec3(coef[2] * spec), lc)
    for c in range(3):
        rgb[b, c, v, u] = wp.clamp(color[c], 0.0, 1.0)
