"""Tests of deepim_warp.symmetry: BOP symmetry sets and the closest symmetric ground truth."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from deepim_warp.checks import ShapeError
from deepim_warp.symmetry import closest_symmetric_pose, symmetric_pose_distances, symmetries_from_bop

FLIP_X_10MM = [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 10, 0, 0, 0, 1]  # half turn about x, then 10 mm along z


def random_poses(n: int, gen: torch.Generator, dtype=torch.float64, device="cpu") -> torch.Tensor:
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T[:, :3, :3] = torch.from_numpy(Rotation.from_quat(q.numpy()).as_matrix())
    T[:, :3, 3] = torch.rand(n, 3, generator=gen, dtype=torch.float64) * 0.2 + torch.tensor([-0.1, -0.1, 0.6],
                                                                                            dtype=torch.float64)
    return T.to(dtype=dtype, device=device)


def rot_z4(angle: float) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.from_numpy(Rotation.from_euler("z", angle).as_matrix())
    return T


def nearest_distance(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    return torch.cdist(A, B, compute_mode="donot_use_mm_for_euclid_dist").min(dim=1).values.max()


def test_no_symmetry_gives_identity():
    syms = symmetries_from_bop({"diameter": 100.0})
    assert syms.shape == (1, 4, 4) and syms.dtype == torch.float32
    assert torch.equal(syms[0], torch.eye(4))


def test_discrete_symmetry_converted_to_metres():
    syms = symmetries_from_bop({"symmetries_discrete": [FLIP_X_10MM]}, dtype=torch.float64)
    assert syms.shape == (2, 4, 4)
    assert torch.equal(syms[0], torch.eye(4, dtype=torch.float64))
    expected = torch.tensor(FLIP_X_10MM, dtype=torch.float64).reshape(4, 4)
    expected[2, 3] = 0.01
    torch.testing.assert_close(syms[1], expected, atol=1e-15, rtol=0)


def test_continuous_symmetry_every_ten_degrees():
    syms = symmetries_from_bop({"symmetries_continuous": [{"axis": [0, 0, 2], "offset": [0, 0, 0]}]},
                               dtype=torch.float64)
    assert syms.shape == (36, 4, 4)
    assert torch.equal(syms[0], torch.eye(4, dtype=torch.float64))
    x = syms[:, :3, :3] @ torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    angles = torch.rad2deg(torch.atan2(x[:, 1], x[:, 0])) % 360
    torch.testing.assert_close(angles, torch.arange(36, dtype=torch.float64) * 10, atol=1e-9, rtol=0)
    torch.testing.assert_close(x[:, 2], torch.zeros(36, dtype=torch.float64), atol=1e-15, rtol=0)
    assert len(symmetries_from_bop({"symmetries_continuous": [{"axis": [0, 0, 1]}]}, n_continuous=4)) == 4


def test_continuous_symmetry_with_offset_fixes_the_axis():
    syms = symmetries_from_bop({"symmetries_continuous": [{"axis": [0, 1, 0], "offset": [20, 0, -10]}]},
                               n_continuous=8, dtype=torch.float64)
    on_axis = torch.tensor([[0.02, 0.5, -0.01, 1.0]], dtype=torch.float64).T
    torch.testing.assert_close((syms @ on_axis)[:, :, 0], on_axis[:, 0].expand(8, 4), atol=1e-15, rtol=0)
    off_axis = torch.tensor([[0.0, 0.0, -0.01, 1.0]], dtype=torch.float64).T
    moved = syms @ off_axis
    # the point 2 cm from the axis turns on a circle of radius 2 cm around it
    r = (moved[:, [0, 2], 0] - torch.tensor([0.02, -0.01], dtype=torch.float64)).norm(dim=-1)
    torch.testing.assert_close(r, torch.full((8,), 0.02, dtype=torch.float64))
    # a quarter turn about +y through the offset: (0, 0, -1 cm) -> (2 cm, 0, 1 cm)
    torch.testing.assert_close(moved[2, :3, 0], torch.tensor([0.02, 0.0, 0.01], dtype=torch.float64),
                               atol=1e-15, rtol=0)


def test_combined_symmetries_map_a_symmetric_object_onto_itself():
    """A ring of points at z = +-5 mm, repeated every 10 degrees about z: symmetric under turns about z and
    under the half turn about x; every combined transform must map the cloud onto itself."""
    info = {
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
        "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]],
    }
    syms = symmetries_from_bop(info, dtype=torch.float64)
    assert syms.shape == (72, 4, 4)
    assert torch.equal(syms[0], torch.eye(4, dtype=torch.float64))
    # discrete-major order, continuous applied after discrete: [36 + 9] = Rz(90 deg) @ flip_x
    Rz90_flip = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], dtype=torch.float64)
    torch.testing.assert_close(syms[36 + 9, :3, :3], Rz90_flip, atol=1e-15, rtol=0)
    flat = syms.reshape(72, 16)
    assert torch.cdist(flat, flat).add(torch.eye(72, dtype=torch.float64)).min() > 1e-3  # all distinct
    a = torch.arange(36, dtype=torch.float64) * math.pi / 18
    ring = torch.stack([0.03 * torch.cos(a), 0.03 * torch.sin(a), torch.full_like(a, 0.005)], -1)
    ring = torch.cat([ring, ring * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)])
    moved = ring @ syms[:, :3, :3].transpose(-1, -2) + syms[:, None, :3, 3]
    for k in range(72):
        assert nearest_distance(moved[k], ring) < 1e-12
    # a cloud that is only symmetric about z fails the flips: the set really holds them
    cup = ring[:36]
    assert max(nearest_distance(cup @ S[:3, :3].T + S[:3, 3], cup).item() for S in syms[36:]) > 1e-3


def test_symmetries_from_bop_bad_input():
    with pytest.raises(TypeError, match="^info:"):
        symmetries_from_bop([FLIP_X_10MM])
    with pytest.raises(ValueError, match=r"^info\['symmetries_discrete'\]\[1\]: expected a list of 16"):
        symmetries_from_bop({"symmetries_discrete": [FLIP_X_10MM, FLIP_X_10MM[:15]]})
    scaled = [2 * v if i in (0, 5, 10) else v for i, v in enumerate(FLIP_X_10MM)]
    with pytest.raises(ValueError, match=r"^info\['symmetries_discrete'\]\[0\]: expected rotation"):
        symmetries_from_bop({"symmetries_discrete": [scaled]})
    with pytest.raises(ValueError, match=r"^info\['symmetries_continuous'\]\[0\]\['axis'\]: expected a non-zero"):
        symmetries_from_bop({"symmetries_continuous": [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]})
    with pytest.raises(ValueError, match=r"^info\['symmetries_continuous'\]\[0\]\['offset'\]"):
        symmetries_from_bop({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, float("nan"), 0]}]})
    with pytest.raises(ValueError, match="^n_continuous:"):
        symmetries_from_bop({}, n_continuous=0)


def square_points() -> torch.Tensor:
    """Points of a square plate, symmetric under quarter turns about z (and nothing else)."""
    g = torch.linspace(-0.04, 0.04, 9, dtype=torch.float64)
    xx, yy = torch.meshgrid(g, g, indexing="ij")
    pts = torch.stack([xx.flatten(), yy.flatten(), torch.zeros(81, dtype=torch.float64)], -1)
    return torch.cat([pts, torch.tensor([[0.0, 0.0, 0.02]], dtype=torch.float64)])


def quarter_turns() -> torch.Tensor:
    return torch.stack([rot_z4(k * math.pi / 2) for k in range(4)])


def test_closest_symmetric_pose_picks_the_matching_turn(device, gen):
    syms, pts = quarter_turns().to(device), square_points().to(device)
    T_gt = random_poses(4, gen, device=device)
    turn = torch.tensor([0, 1, 2, 3], device=device)
    wobble = torch.stack([rot_z4(0.1), rot_z4(-0.2), rot_z4(0.3), rot_z4(0.0)]).to(device)
    T_est = T_gt @ syms[turn] @ wobble
    T_est[:, :3, 3] += 0.003
    T_closest, idx = closest_symmetric_pose(T_est, T_gt, syms, pts, return_index=True)
    assert idx.tolist() == [0, 1, 2, 3]
    torch.testing.assert_close(T_closest, T_gt @ syms[turn])
    # the identity wins when the estimate is the ground truth
    assert closest_symmetric_pose(T_gt, T_gt, syms, pts, return_index=True)[1].tolist() == [0, 0, 0, 0]


def test_closest_symmetric_pose_continuous_picks_nearest_step(gen):
    syms = symmetries_from_bop({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
                               dtype=torch.float64)
    pts = square_points()
    T_gt = random_poses(2, gen)
    T_est = T_gt @ torch.stack([rot_z4(math.radians(37)), rot_z4(math.radians(-62))])
    _, idx = closest_symmetric_pose(T_est, T_gt, syms, pts, return_index=True)
    assert idx.tolist() == [4, 30]  # 40 deg and 300 deg = -60 deg


def test_distances_by_hand_and_chunking_invariant(gen):
    syms, pts = quarter_turns(), square_points()
    T_gt = random_poses(3, gen)
    T_est = T_gt.clone()
    T_est[:, :3, 3] += torch.tensor([0.0, 0.0, 0.01], dtype=torch.float64)  # 1 cm shift in the camera frame
    D = symmetric_pose_distances(T_est, T_gt, syms, pts)
    assert D.shape == (3, 4)
    torch.testing.assert_close(D[:, 0], torch.full((3,), 0.01, dtype=torch.float64))
    brute = torch.stack([
        torch.stack([((pts @ T_est[b, :3, :3].T + T_est[b, :3, 3])
                      - (pts @ (T_gt[b] @ S)[:3, :3].T + (T_gt[b] @ S)[:3, 3])).norm(dim=-1).mean()
                     for S in syms]) for b in range(3)])
    torch.testing.assert_close(D, brute, atol=1e-14, rtol=0)
    assert torch.equal(symmetric_pose_distances(T_est, T_gt, syms, pts, max_elements=100), D)


def test_closest_symmetric_pose_is_differentiable_in_T_gt(gen):
    syms, pts = quarter_turns(), square_points()
    T_gt = random_poses(2, gen).requires_grad_(True)
    T_est = (T_gt @ syms[2]).detach()
    out = closest_symmetric_pose(T_est, T_gt, syms, pts)
    out[:, :3, 3].sum().backward()
    assert T_gt.grad is not None and bool(torch.isfinite(T_gt.grad).all())


def test_closest_symmetric_pose_bad_input(gen):
    syms, pts, T = quarter_turns(), square_points(), random_poses(2, gen)
    with pytest.raises(ShapeError, match="^T_est:"):
        closest_symmetric_pose(T[0], T, syms, pts)
    with pytest.raises(ShapeError, match="^T_gt:"):
        closest_symmetric_pose(T, T[:1], syms, pts)
    with pytest.raises(ShapeError, match="^syms:"):
        closest_symmetric_pose(T, T, syms[0], pts)
    with pytest.raises(ShapeError, match="^points:"):
        closest_symmetric_pose(T, T, syms, pts[:, :2])
    bad = syms.clone()
    bad[1, :3, :3] *= 0.5
    with pytest.raises(ValueError, match="^syms: expected rotation"):
        closest_symmetric_pose(T, T, bad, pts)
    with pytest.raises(TypeError, match="^return_index: expected a bool, got 'no'$"):
        closest_symmetric_pose(T, T, syms, pts, return_index="no")  # was taken as True: a tuple came back
    assert isinstance(closest_symmetric_pose(T, T, syms, pts, return_index=np.bool_(False)), torch.Tensor)


# --------------------------------------------------------------------------------------------------------------
# symmetries found on the mesh: known groups of simple solids, each transform checked by rendering


def _solid(tm, color=(0.7, 0.7, 0.7), vertex_colors=None, name="solid"):
    from deepim_warp.mesh import mesh_from_trimesh

    if vertex_colors is not None:
        tm.visual.vertex_colors = vertex_colors
    return mesh_from_trimesh(tm, "m", 500, torch.tensor(color), name, 0, 1.0)


def _renders_equal(mesh, syms: torch.Tensor) -> None:
    """T and T @ S render the same image (all but a few silhouette pixels), for a pose that shows 3 faces."""
    from deepim_warp.geometry import euler_to_rotation_matrix
    from deepim_warp.render import render

    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = euler_to_rotation_matrix(torch.tensor([0.7, -0.5, 0.3], dtype=torch.float64))
    T[2, 3] = 0.5
    K = torch.tensor([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
    poses = (T[None] @ syms.double()).float()
    out = render(mesh, poses, K, size=(240, 320))
    masks = out.mask > 0.5
    ref_mask, ref_rgb = masks[0], out.rgb[0]
    for k in range(1, len(syms)):
        assert (masks[k] != ref_mask).float().mean() < 0.003, k
        both = (masks[k] & ref_mask)[0]
        assert (out.rgb[k] - ref_rgb).abs().amax(0)[both].mean() < 0.01, k


def _angles_about(syms: torch.Tensor, axis) -> list[float]:
    """The turn angles (degrees) of rotations about ``axis``; an error if one turns about another axis."""
    out = []
    a = torch.tensor(axis, dtype=torch.float64)
    for S in syms.double():
        rv = torch.from_numpy(Rotation.from_matrix(S[:3, :3].numpy()).as_rotvec())
        angle = float(rv.norm())
        assert angle < 1e-4 or abs(abs(float(rv @ a)) - angle) < 1e-3, (rv, a)
        out.append(math.degrees(angle))
    return out


def test_a_box_of_three_sizes_has_its_three_half_turns():
    import trimesh

    from deepim_warp.mesh import make_box
    from deepim_warp.symmetry import find_symmetries

    box = make_box((0.08, 0.06, 0.04))
    syms = find_symmetries(box)
    assert syms.shape == (4, 4, 4) and torch.equal(syms[0], torch.eye(4))
    angles = sorted(round(float(torch.from_numpy(Rotation.from_matrix(S[:3, :3].double().numpy()).as_rotvec())
                                .norm()) * 180 / math.pi) for S in syms)
    assert angles == [0, 180, 180, 180]
    torch.testing.assert_close(syms[:, :3, 3], torch.zeros(4, 3), rtol=0, atol=1e-4)  # about its centre
    _renders_equal(box, syms)
    # One red face (+z): only the half turn about z keeps it where it was.
    tm = trimesh.creation.box(extents=[0.08, 0.06, 0.04])
    tm = trimesh.Trimesh(tm.vertices[tm.faces].reshape(-1, 3), torch.arange(36).reshape(12, 3).numpy(), process=False)
    top = (tm.vertices[:, 2] > 0.019).reshape(12, 3).all(1).repeat(3)
    colors = torch.where(torch.from_numpy(top)[:, None], torch.tensor([230, 30, 30, 255]),
                         torch.tensor([180, 180, 180, 255])).numpy()
    marked = _solid(tm, vertex_colors=colors, name="marked box")
    syms = find_symmetries(marked)
    assert len(syms) == 2 and sorted(_angles_about(syms, [0, 0, 1])) == pytest.approx([0, 180], abs=1e-3)
    _renders_equal(marked, syms)


def test_a_square_prism_has_the_eight_turns_of_its_square():
    from deepim_warp.mesh import make_box
    from deepim_warp.symmetry import find_symmetries

    prism = make_box((0.05, 0.05, 0.12))
    syms = find_symmetries(prism)
    assert len(syms) == 8  # 4 turns about z, 4 half turns across it
    about_z = [S for S in syms if abs(float(S[2, 2]) - 1.0) < 1e-5]
    assert sorted(round(a) for a in _angles_about(torch.stack(about_z), [0, 0, 1])) == [0, 90, 90, 180]
    _renders_equal(prism, syms)


def test_a_cube_turned_in_its_model_frame_keeps_its_24_turns():
    """A cube's principal axes are any three (equal moments): its turns must be found whatever its orientation,
    as a group (each product and inverse in the set) of 24 turns, each rendering the same."""
    import trimesh

    from deepim_warp.symmetry import find_symmetries

    tm = trimesh.creation.box(extents=[0.06, 0.06, 0.06])
    R = torch.eye(4, dtype=torch.float64)
    R[:3, :3] = torch.from_numpy(Rotation.random(random_state=2).as_matrix())
    tm.apply_transform(R.numpy())
    cube = _solid(tm, name="turned cube")
    syms = find_symmetries(cube)
    assert len(syms) == 24 and torch.equal(syms[0], torch.eye(4))
    S = syms.double()
    flat = S.reshape(24, 16)
    products = (S[:, None] @ S[None]).reshape(-1, 16)
    assert torch.cdist(products, flat).min(dim=1).values.max() < 1e-5
    # every turn maps the cube's corners onto its corners (brute force over all pairs)
    corners = torch.from_numpy(tm.vertices).double()
    for T in S:
        assert nearest_distance(corners @ T[:3, :3].T + T[:3, 3], corners) < 1e-6
    _renders_equal(cube, syms[::3])


def test_a_cylinder_turns_continuously_and_flips_and_a_cone_only_turns():
    import trimesh

    from deepim_warp.symmetry import find_symmetries

    cyl = _solid(trimesh.creation.cylinder(radius=0.03, height=0.1, sections=64), name="cylinder")
    syms = find_symmetries(cyl, continuous_steps=36)
    assert len(syms) == 72  # every 10 degrees about z, each also flipped end over end
    turns = [S for S in syms if float(S[2, 2]) > 0]
    assert sorted(round(a) for a in _angles_about(torch.stack(turns), [0, 0, 1])) == sorted(
        [0] + [min(10 * k, 360 - 10 * k) for k in range(1, 36)])
    _renders_equal(cyl, syms[::9])
    cone = _solid(trimesh.creation.cone(radius=0.03, height=0.08, sections=64), name="cone")
    syms = find_symmetries(cone, continuous_steps=36)
    assert len(syms) == 36 and all(float(S[2, 2]) > 0.999 for S in syms)  # no flip: its tip would move
    tip = torch.tensor([0.0, 0.0, 0.08])
    for S in syms:  # the turns are about the cone's own axis: they keep its tip in place
        torch.testing.assert_close(S[:3, :3] @ tip + S[:3, 3], tip, rtol=0, atol=1e-4)
    _renders_equal(cone, syms[::6])


def test_a_mug_handle_or_a_colour_band_breaks_the_turns():
    import trimesh

    from deepim_warp.symmetry import find_symmetries

    body = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=64)
    handle = trimesh.creation.box(extents=[0.02, 0.01, 0.06])
    handle.apply_translation([0.05, 0.0, 0.0])
    mug = _solid(trimesh.util.concatenate([body, handle]), name="mug")
    syms = find_symmetries(mug, continuous_steps=36)
    assert len(syms) <= 4  # what the handle allows: its mirror-like half turns, never a turn about the body
    for S in syms[1:]:
        assert abs(float(S[2, 2]) - 1.0) > 1e-3 or abs(float(S[0, 0]) - 1.0) < 1e-6
    _renders_equal(mug, syms)
    # The same cylinder with a coloured band around one end: it still turns, but no longer flips.
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=64)
    cyl = trimesh.Trimesh(cyl.vertices[cyl.faces].reshape(-1, 3),
                          torch.arange(3 * len(cyl.faces)).reshape(-1, 3).numpy(), process=False)
    band = torch.from_numpy(cyl.vertices[cyl.faces].mean(1)[:, 2] > 0.02).repeat_interleave(3)
    colors = torch.where(band[:, None], torch.tensor([20, 60, 200, 255]), torch.tensor([200, 200, 200, 255])).numpy()
    banded = _solid(cyl, vertex_colors=colors, name="banded")
    syms = find_symmetries(banded, continuous_steps=36)
    assert len(syms) == 36 and all(float(S[2, 2]) > 0.999 for S in syms)


def test_vertex_colours_and_a_texture_both_count():
    """The renderer multiplies the vertex colours by the texture: a texture that breaks a turn breaks it even under
    white vertex colours (each turn kept must render the same)."""
    from deepim_warp.mesh import make_box
    from deepim_warp.symmetry import find_symmetries

    box = make_box((0.08, 0.06, 0.04))
    V = box.vertices.double()
    box.uvs = torch.stack([V[:, 0] / 0.08 + 0.5, V[:, 1] / 0.06 + 0.5], 1).float()
    tex = torch.full((3, 8, 8), 0.7)
    tex[:, :, :4] = torch.tensor([0.9, 0.1, 0.1])[:, None, None]  # the half u < 0.5 red: x < 0 red
    box.texture = tex
    textured = find_symmetries(box)
    box.vertex_colors = torch.ones(box.num_vertices, 3)
    both = find_symmetries(box)
    assert len(both) == len(textured) == 2  # the half turn about x keeps x < 0 where it was; the others do not
    _renders_equal(box, both)


def test_find_symmetries_bad_input():
    from deepim_warp.mesh import make_box
    from deepim_warp.symmetry import find_symmetries

    with pytest.raises(TypeError, match="mesh"):
        find_symmetries("box.ply")
    with pytest.raises(ValueError, match="color_tol"):
        find_symmetries(make_box(), color_tol=0)
    with pytest.raises(ValueError, match="continuous_steps"):
        find_symmetries(make_box(), continuous_steps=0)
    # seed: -1 and 1.5 came to numpy's "expected non-negative integer" / SeedSequence errors, and None took a fresh
    # seed from the OS (a different set each call, where the finder is deterministic)
    for seed in (-1, 1.5, None, True, "0"):
        with pytest.raises(ValueError, match=f"^seed: expected an int >= 0, got {re.escape(repr(seed))}$"):
            find_symmetries(make_box(), seed=seed, samples=100, reference=200)


def test_symmetric_pose_distances_max_elements_is_checked(gen):
    # 0, -1 and 1.5 ran (a chunk of one sample each), "x" and None ended in a bare TypeError from //
    T = torch.eye(4, dtype=torch.float64)[None]
    points = torch.rand(20, 3, generator=gen, dtype=torch.float64)
    for bad in (0, -1, 1.5, True, "x", None):
        with pytest.raises(ValueError, match=f"^max_elements: expected an int >= 1, got {re.escape(repr(bad))}$"):
            symmetric_pose_distances(T, T, T[:1], points, max_elements=bad)
        # (closest_symmetric_pose, whose docstring names it too, took them unchecked: "x" a bare TypeError)
        with pytest.raises(ValueError, match=f"^max_elements: expected an int >= 1, got {re.escape(repr(bad))}$"):
            closest_symmetric_pose(T, T, T[:1], points, max_elements=bad)
