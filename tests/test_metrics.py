"""Tests of deepim_warp.metrics against hand-worked answers and brute-force references."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from deepim_warp.checks import ShapeError
from deepim_warp.metrics import (
    Evaluator,
    add,
    add_accuracy,
    adds,
    auc,
    deg_cm_accuracy,
    model_diameter,
    pose_errors,
    proj2d,
    proj2d_accuracy,
    rotation_error,
    translation_error,
)

K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def pose(R: np.ndarray | None = None, t=(0.0, 0.0, 1.0), dtype=torch.float64) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    if R is not None:
        T[:3, :3] = torch.from_numpy(R)
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T.to(dtype)


def rz(deg: float) -> np.ndarray:
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def random_poses(n: int, gen: torch.Generator, dtype=torch.float64, device="cpu") -> torch.Tensor:
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T[:, :3, :3] = torch.from_numpy(Rotation.from_quat(q.numpy()).as_matrix())
    T[:, :3, 3] = torch.rand(n, 3, generator=gen, dtype=torch.float64) * 0.2 + torch.tensor([-0.1, -0.1, 0.7],
                                                                                            dtype=torch.float64)
    return T.to(dtype=dtype, device=device)


def plate_points() -> torch.Tensor:
    """A flat square plate in the object's xy plane: symmetric under quarter turns about z."""
    g = torch.linspace(-0.05, 0.05, 11, dtype=torch.float64)
    xx, yy = torch.meshgrid(g, g, indexing="ij")
    return torch.stack([xx.flatten(), yy.flatten(), torch.zeros(121, dtype=torch.float64)], -1)


def quarter_turns() -> torch.Tensor:
    return torch.stack([pose(rz(90 * k), (0, 0, 0)) for k in range(4)])


# --------------------------------------------------------------------------------------------------------------
# per-sample errors by hand


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_one_centimetre_shift(device, dtype):
    pts = plate_points().to(device=device, dtype=dtype)
    T_gt = pose(rz(20), (0.05, -0.02, 1.0), dtype).to(device)[None]
    T_est = T_gt.clone()
    T_est[:, 0, 3] += 0.01
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    assert add(T_est, T_gt, pts).item() == pytest.approx(0.01, abs=tol)
    assert translation_error(T_est, T_gt).item() == pytest.approx(1.0, abs=tol * 100)
    assert rotation_error(T_est, T_gt).item() == pytest.approx(0.0, abs=1e-3)
    assert 0.0 < adds(T_est, T_gt, pts).item() <= 0.01 + tol
    # every plate point is at depth 1 m: a 1 cm shift in x moves each projection by fx * 0.01 = 5 px
    assert proj2d(T_est, T_gt, pts, K.to(device=device, dtype=dtype)).item() == pytest.approx(5.0, abs=1e-4)


def test_rotation_error_and_proj2d_by_hand():
    T_gt = torch.stack([pose(None), pose(None)])
    T_est = torch.stack([pose(rz(30)), pose(None, (0.0, 0.0, 2.0))])
    torch.testing.assert_close(rotation_error(T_est, T_gt), torch.tensor([30.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(translation_error(T_est, T_gt), torch.tensor([0.0, 100.0], dtype=torch.float64))
    pts = torch.tensor([[0.1, 0.0, 0.0], [0.0, -0.2, 0.0]], dtype=torch.float64)
    # sample 1: depth 1 m -> 2 m halves the offsets from the principal point: 50 px -> 25 px, 100 -> 50 px
    # sample 0: (0.1, 0) turned 30 deg: a chord of 2 * 50 px * sin(15 deg) in the image, same for 100 px
    chord = 2 * math.sin(math.radians(15))
    expected = torch.tensor([(50 * chord + 100 * chord) / 2, (25 + 50) / 2], dtype=torch.float64)
    torch.testing.assert_close(proj2d(T_est, T_gt, pts, K), expected)
    torch.testing.assert_close(proj2d(T_est, T_gt, pts, K.expand(2, 3, 3)), expected)


def test_symmetric_object_turned_by_its_symmetry(device):
    pts, syms = plate_points().to(device), quarter_turns().to(device)
    T_gt = pose(rz(10), (0.02, 0.01, 0.8)).to(device)[None]
    T_est = T_gt @ syms[1]
    assert adds(T_est, T_gt, pts).item() == pytest.approx(0.0, abs=1e-12)
    assert add(T_est, T_gt, pts).item() > 0.03
    errs = pose_errors(T_est, T_gt, pts, K.to(device), syms)
    assert errs["rot_deg"].item() == pytest.approx(0.0, abs=1e-5)
    assert errs["trans_cm"].item() == pytest.approx(0.0, abs=1e-9)
    assert errs["proj2d_px"].item() == pytest.approx(0.0, abs=1e-9)
    assert errs["add(-s)"].item() == pytest.approx(0.0, abs=1e-12)
    assert deg_cm_accuracy(errs["rot_deg"], errs["trans_cm"])[5.0] == 100.0
    # without its symmetries the same estimate is 90 degrees off and fails
    plain = pose_errors(T_est, T_gt, pts, K.to(device))
    assert plain["rot_deg"].item() == pytest.approx(90.0, abs=1e-6)
    assert deg_cm_accuracy(plain["rot_deg"], plain["trans_cm"])[10.0] == 0.0
    assert plain["add(-s)"].item() == pytest.approx(plain["add"].item())


def test_symmetric_errors_are_against_every_equivalent_pose_as_brute_force(device):
    """The paper's appendix: an estimate matches when it is within the thresholds of one symmetric ground truth.
    A ring of points slightly out of round (so no turn is exact and the closest by point distance is nearly
    arbitrary), 36 turns about an axis through (1, 2, 0) cm (so translations differ by turn), estimates a few
    degrees and centimetres off: every error against a loop over the turns, in float64."""
    gen = torch.Generator().manual_seed(5)
    a = torch.linspace(0, 2 * math.pi, 201, dtype=torch.float64)[:-1]
    r = 0.04 * (1 + 0.004 * torch.cos(3 * a))
    off = torch.tensor([0.01, 0.02, 0.0], dtype=torch.float64)
    pts = torch.stack([r * torch.cos(a), r * torch.sin(a), 0.02 * torch.sin(5 * a) ** 2], -1) + off
    syms = []
    for k in range(36):
        S = pose(rz(10 * k), (0, 0, 0))
        S[:3, 3] = off - S[:3, :3] @ off  # the turn about the axis through off
        syms.append(S)
    syms = torch.stack(syms)
    B = 40
    T_gt = random_poses(B, gen)
    axis = torch.randn(B, 3, generator=gen, dtype=torch.float64)
    angle = torch.rand(B, 1, generator=gen, dtype=torch.float64) * math.radians(8)
    delta = torch.from_numpy(Rotation.from_rotvec((axis / axis.norm(dim=1, keepdim=True) * angle).numpy())
                             .as_matrix())
    T_est = T_gt.clone()
    T_est[:, :3, :3] = T_gt[:, :3, :3] @ delta @ syms[torch.randint(0, 36, (B,), generator=gen), :3, :3]
    T_est[:, :3, 3] += torch.randn(B, 3, generator=gen, dtype=torch.float64) * 0.03
    got = pose_errors(T_est.to(device), T_gt.to(device), pts.to(device), K.to(device), syms.to(device))

    rot = torch.stack([rotation_error(T_est, T_gt @ S) for S in syms], 1)
    trans = torch.stack([translation_error(T_est, T_gt @ S) for S in syms], 1)
    prj = torch.stack([proj2d(T_est, T_gt @ S, pts, K) for S in syms], 1)
    torch.testing.assert_close(got["proj2d_px"].cpu(), prj.min(1).values)
    for n in (2.0, 5.0, 10.0):  # (n deg, n cm) passes exactly when one turn is within both thresholds
        want = ((rot < n) & (trans < n)).any(1)
        assert torch.equal((got["rot_deg"] < n) & (got["trans_cm"] < n), want.to(device)), n
    assert 0 < ((rot < 5) & (trans < 5)).any(1).sum() < B  # the case is not trivial
    worst = torch.maximum(rot, trans)  # the reported pair is the one of the best turn
    torch.testing.assert_close(torch.maximum(got["rot_deg"], got["trans_cm"]).cpu(), worst.min(1).values)


def brute_adds(T_est: torch.Tensor, T_gt: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    out = []
    for b in range(T_est.shape[0]):
        gt = pts @ T_gt[b, :3, :3].T + T_gt[b, :3, 3]
        est = pts @ T_est[b, :3, :3].T + T_est[b, :3, 3]
        d = (gt[:, None, :] - est[None, :, :]).norm(dim=-1)
        out.append(d.min(dim=1).values.mean())
    return torch.stack(out)


def test_adds_matches_brute_force_and_chunking_is_exact(gen):
    pts = torch.rand(60, 3, generator=gen, dtype=torch.float64) * 0.1 - 0.05
    T_gt = random_poses(4, gen)
    T_est = T_gt.clone()
    T_est[:, :3, 3] += torch.randn(4, 3, generator=gen, dtype=torch.float64) * 0.01
    T_est[1:] = random_poses(3, gen)
    ref = brute_adds(T_est, T_gt, pts)
    full = adds(T_est, T_gt, pts)
    torch.testing.assert_close(full, ref, atol=1e-14, rtol=0)
    for max_elements in (1, 59, 61, 1000):
        assert torch.equal(adds(T_est, T_gt, pts, max_elements=max_elements), full)
    assert bool((full <= add(T_est, T_gt, pts) + 1e-15).all())


def test_model_diameter_exact_and_chunked():
    corners = torch.tensor([[x, y, z] for x in (0, 0.1) for y in (0, 0.2) for z in (0, 0.3)], dtype=torch.float64)
    d = math.sqrt(0.1**2 + 0.2**2 + 0.3**2)
    assert model_diameter(corners) == pytest.approx(d, abs=1e-15)
    assert model_diameter(corners, max_elements=3) == model_diameter(corners)


# --------------------------------------------------------------------------------------------------------------
# accuracies and AUC


def test_threshold_helpers_by_hand():
    rot = torch.tensor([1.0, 3.0, 4.0, 9.0])
    trans = torch.tensor([1.0, 1.0, 6.0, 11.0])
    assert deg_cm_accuracy(rot, trans) == {2.0: 25.0, 5.0: 50.0, 10.0: 75.0}
    dist = torch.tensor([0.001, 0.004, 0.009, 0.02])  # diameter 0.1 m: thresholds 2, 5, 10 mm
    assert add_accuracy(dist, 0.1) == {0.02: 25.0, 0.05: 50.0, 0.1: 75.0}
    assert proj2d_accuracy(torch.tensor([1.0, 4.9, 5.0, 12.0])) == {2.0: 25.0, 5.0: 50.0, 10.0: 75.0}


def test_auc_extremes_and_hand_values():
    assert auc(torch.zeros(7)).item() == pytest.approx(100.0)
    assert auc(torch.tensor([0.11, 0.5, float("inf")])).item() == 0.0
    # sorted within 10 cm: 2, 4, 6 cm with accuracies 1/4, 2/4, 3/4 (the 20 cm sample never counts); VOCap
    # credits each interval with the accuracy at its right end:
    # (0.02 * 1/4 + 0.02 * 2/4 + 0.02 * 3/4 + 0.04 * 3/4) / 0.1 = 60 %
    hand = torch.tensor([0.02, 0.04, 0.2, 0.06], dtype=torch.float64)
    assert auc(hand).item() == pytest.approx(60.0, abs=1e-12)
    # ties: 1 cm twice -> 0.01 * 1/2 + 0.09 * 1 = 0.095 -> 95 %
    assert auc(torch.tensor([0.01, 0.01], dtype=torch.float64)).item() == pytest.approx(95.0, abs=1e-12)
    # a constant error e over n samples gives (e / n + 0.1 - e) / 0.1
    assert auc(torch.full((5,), 0.025, dtype=torch.float64)).item() == pytest.approx(80.0, abs=1e-12)


def test_exact_auc_is_the_area_under_the_step_curve(gen):
    # one sample at 6 cm: accuracy 0 up to 6 cm, 1 after: 40 % (VOCap says 100)
    one = torch.tensor([0.06], dtype=torch.float64)
    assert auc(one, method="exact").item() == pytest.approx(40.0) and auc(one).item() == pytest.approx(100.0)
    hand = torch.tensor([0.02, 0.04, 0.2, 0.06], dtype=torch.float64)  # (0.02/4 + 0.02*2/4 + 0.04*3/4) / 0.1
    assert auc(hand, method="exact").item() == pytest.approx(45.0, abs=1e-12)
    # against a numerical integral of the accuracy curve on a fine grid
    d = torch.rand(37, generator=gen, dtype=torch.float64) * 0.15
    s = torch.linspace(0, 0.1, 200_001, dtype=torch.float64)
    curve = (d[None] <= s[:, None]).double().mean(dim=1)
    assert auc(d, method="exact").item() == pytest.approx(100 * torch.trapezoid(curve, s).item() / 0.1, abs=1e-3)
    with pytest.raises(ValueError, match="method"):
        auc(d, method="trapz")


def vocap_reference(distances: np.ndarray, max_distance: float = 0.1) -> float:
    """Line-by-line transcription of the YCB_Video_toolbox evaluation (evaluate_poses_keyframe.m + VOCap)."""
    D = distances.copy()
    D[D > max_distance] = np.inf
    d = np.sort(D)
    n = d.size
    accuracy = np.cumsum(np.ones(n)) / n
    index = np.isfinite(d)
    rec, prec = d[index], accuracy[index]
    if rec.size == 0:
        return 0.0
    mrec = np.concatenate([[0.0], rec, [0.1]])
    mpre = np.concatenate([[0.0], prec, [prec[-1]]])
    for i in range(1, mpre.size):
        mpre[i] = max(mpre[i], mpre[i - 1])
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) * 10 * 100)


def test_auc_matches_posecnn_vocap(gen):
    for n in (1, 5, 50, 333):
        d = torch.rand(n, generator=gen, dtype=torch.float64) * 0.15
        d[: n // 5] = torch.round(d[: n // 5] * 100) / 100  # some ties
        assert auc(d).item() == pytest.approx(vocap_reference(d.numpy()), abs=1e-9)


# --------------------------------------------------------------------------------------------------------------
# evaluator


def test_evaluator_summary_and_tables(tmp_path):
    pts, syms = plate_points(), quarter_turns()
    ev = Evaluator()
    ev.register_object(1, pts, diameter=0.1414, name="plate")
    ev.register_object(2, pts, diameter=0.1414, symmetries=syms, name="square")
    T_gt = torch.stack([pose(rz(5), (0.0, 0.0, 1.0)), pose(rz(-5), (0.05, 0.0, 1.0))])
    shift3 = T_gt.clone()
    shift3[:, 0, 3] += 0.03  # ADD 3 cm: fails 0.1d = 1.4 cm, (2deg, 2cm) and 5 px (15 px)
    ok = T_gt.clone()
    ok[:, 0, 3] += 0.001  # ADD 1 mm, 0.1 cm, 0.5 px: passes everything but ADD 0.02d (2.8 mm): it passes too
    # plate: initial poses both 3 cm off, refined: one fixed, one still 3 cm off
    ev.add(1, 0, shift3, T_gt, K)
    ev.add(1, 1, torch.stack([ok[0], shift3[1]]), T_gt, K)
    # square: initial poses both turned by its symmetry (exact under ADD-S), refined the same
    turned = T_gt @ syms[1]
    ev.add(2, 0, turned, T_gt, K)
    ev.add(2, 1, turned, T_gt, K[None].expand(2, 3, 3))
    s = ev.summary()
    plate0 = s["objects"][1]["iterations"][0]
    plate1 = s["objects"][1]["iterations"][1]
    square1 = s["objects"][2]["iterations"][1]
    assert plate0["n"] == 2 and plate0["add(-s)_0.1d"] == 0.0 and plate0["deg_cm_5"] == 100.0
    assert plate0["proj2d_5px"] == 0.0 and plate0["proj2d_10px"] == 0.0
    assert plate0["auc_add"] == pytest.approx(70.0, abs=1e-6)  # exact: accuracy 1 from 3 cm to 10 cm
    assert plate1["add(-s)_0.1d"] == 50.0 and plate1["proj2d_5px"] == 50.0 and plate1["deg_cm_2"] == 50.0
    assert plate1["auc_add"] == pytest.approx(100 * (0.029 * 0.5 + 0.07 * 1.0) / 0.1, abs=1e-6)
    assert s["objects"][2]["symmetric"] is True
    assert square1["add(-s)_0.1d"] == 100.0 and square1["deg_cm_2"] == 100.0 and square1["proj2d_2px"] == 100.0
    assert square1["auc_add(-s)"] == pytest.approx(100.0) and square1["auc_add-s"] == pytest.approx(100.0)
    # plain ADD does not forgive the quarter turn (ADD = sqrt(2) * mean |x| = 5.4 cm)
    assert square1["auc_add"] == pytest.approx(auc(add(turned, T_gt, pts), method="exact").item())
    assert square1["auc_add"] < 80.0
    assert s["mean"][1]["add(-s)_0.1d"] == 75.0 and s["mean"][1]["n"] == 4
    assert s["mean"][0]["add(-s)_0.1d"] == 50.0

    text = ev.format_tables()
    lines = text.splitlines()
    row = next(line for line in lines if line.startswith("ADD(-S) 0.1d"))
    assert [c.strip() for c in row.split("|")[1:]] == ["50.0", "75.0"]
    row = next(line for line in lines if line.startswith("Proj.2D 5px"))
    assert [c.strip() for c in row.split("|")[1:]] == ["50.0", "75.0"]
    header = next(line for line in lines if line.startswith("metric"))
    assert [c.strip() for c in header.split("|")] == ["metric", "init", "iter 1"]
    plate_row = next(line for line in lines if line.startswith("plate"))
    # 3 cm is within (5deg, 5cm): both plate samples pass it
    assert [c.strip() for c in plate_row.split("|")[1:]] == ["50.0", "100.0", "50.0",
                                                              f"{plate1['auc_add(-s)']:.1f}", "2"]
    square_row = next(line for line in lines if line.startswith("square *"))
    assert [c.strip() for c in square_row.split("|")[1:]] == ["100.0", "100.0", "100.0", "100.0", "2"]
    mean_row = next(line for line in lines if line.startswith("MEAN"))
    assert [c.strip() for c in mean_row.split("|")[1:4]] == ["75.0", "100.0", "75.0"]
    # aligned: every row of a table has its separators at the same columns
    table2 = text.split("\n\n")[1].splitlines()[1:]
    bars = {tuple(i for i, ch in enumerate(line) if ch == "|") for line in table2 if "|" in line}
    assert len(bars) == 1
    assert "at init" in ev.format_tables(iteration=0)

    path = tmp_path / "results.json"
    ev.to_json(path)
    loaded = json.loads(path.read_text())
    assert loaded["objects"]["1"]["iterations"]["1"]["add(-s)_0.1d"] == 50.0
    assert loaded["mean"]["1"]["n"] == 4


def test_evaluator_bad_input():
    ev = Evaluator()
    pts = plate_points()
    with pytest.raises(ShapeError, match="^points:"):
        ev.register_object(1, pts[:, :2], diameter=0.1)
    with pytest.raises(ValueError, match="^diameter:"):
        ev.register_object(1, pts, diameter=-1.0)
    with pytest.raises(ShapeError, match="^symmetries:"):
        ev.register_object(1, pts, diameter=0.1, symmetries=torch.eye(4))
    ev.register_object(1, pts, diameter=0.1)
    with pytest.raises(ValueError, match="^obj_id:"):
        ev.register_object(1, pts, diameter=0.1)
    T = pose()[None]
    with pytest.raises(KeyError, match="obj_id"):
        ev.add(7, 0, T, T, K)
    with pytest.raises(ValueError, match="^iteration:"):
        ev.add(1, -1, T, T, K)
    with pytest.raises(ShapeError, match="^T_est:"):
        ev.add(1, 0, T[0], T, K)
    with pytest.raises(ShapeError, match="^K:"):
        ev.add(1, 0, T, T, K.expand(2, 3, 3))
    for bad in (math.inf, math.nan, True, 0.0, "0.1"):
        with pytest.raises(ValueError, match="^auc_max_threshold:"):
            Evaluator(auc_max_threshold=bad)


def test_an_estimate_at_or_behind_the_camera_fails_proj2d_and_the_summary_still_runs():
    pts = plate_points()
    T_gt = pose(None, (0.0, 0.0, 1.0))[None].repeat(3, 1, 1)
    T_est = T_gt.clone()
    T_est[0, 2, 3] = 0.0  # the plate's centre on the camera centre: 0 / 0 before
    T_est[1, 2, 3] = -1.0  # behind the camera: a mirrored, finite figure before
    T_est[2, 0, 3] += 0.01
    err = proj2d(T_est, T_gt, pts, K)
    assert math.isinf(err[0]) and math.isinf(err[1]) and err[2].item() == pytest.approx(5.0)
    ev = Evaluator()
    ev.register_object(1, pts, diameter=0.1414)
    ev.add(1, 0, T_est, T_gt, K)
    assert ev.summary()["mean"][0]["proj2d_10px"] == pytest.approx(100 / 3)


def test_to_json_keeps_the_old_file_when_the_summary_fails(tmp_path, monkeypatch):
    ev = Evaluator()
    ev.register_object(1, plate_points(), diameter=0.1414)
    ev.add(1, 0, pose()[None], pose()[None], K)
    path = tmp_path / "results.json"
    ev.to_json(path)
    before = path.read_bytes()
    monkeypatch.setattr(Evaluator, "summary", lambda self: {"bad": object()})  # not serialisable
    with pytest.raises(TypeError):
        ev.to_json(path)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_max_elements_is_checked_wherever_it_is_an_argument(gen):
    # adds checked it; model_diameter, pose_errors and Evaluator ran with 0, -1, 1.5 or True (a chunk of one row
    # each) and ended in a bare TypeError from // (Evaluator: from int()) on "x" and None
    pts = plate_points()
    T = random_poses(2, gen)
    calls = (lambda me: model_diameter(pts, max_elements=me), lambda me: pose_errors(T, T, pts, K, max_elements=me),
             lambda me: Evaluator(max_elements=me))
    for call in calls:
        for bad in (0, -1, 1.5, True, "x", None):
            with pytest.raises(ValueError, match=f"^max_elements: expected an int >= 1, got {re.escape(repr(bad))}$"):
                call(bad)


def test_metrics_bad_input(gen):
    pts = plate_points()
    T = random_poses(2, gen)
    with pytest.raises(ShapeError, match="^T_est:"):
        add(T[0], T, pts)
    with pytest.raises(ShapeError, match="^T_gt:"):
        adds(T, T[:1], pts)
    with pytest.raises(ShapeError, match="^points:"):
        add(T, T, pts[None])
    with pytest.raises(ShapeError, match="^K:"):
        proj2d(T, T, pts, K[:2])
    nan = T.clone()
    nan[0, 1, 3] = float("nan")
    with pytest.raises(ValueError, match="^T_gt: expected finite"):
        translation_error(T, nan)
    skew = T.clone()
    skew[1, :3, :3] = skew[1, :3, :3] * 0.9
    with pytest.raises(ValueError, match=r"^T_est: expected rotation matrices .*\|R R\^T - I\| = 0\.19"):
        rotation_error(skew, T)
    with pytest.raises(TypeError, match="^T_gt: expected dtype"):
        add(T, T.float(), pts)
    with pytest.raises(ValueError, match="^max_elements:"):
        adds(T, T, pts, max_elements=0)
    with pytest.raises(ShapeError, match="^distances:"):
        auc(torch.zeros(2, 2))
    with pytest.raises(ValueError, match="^distances: expected no NaN"):
        auc(torch.tensor([0.1, float("nan")]))
    with pytest.raises(ShapeError, match="^trans_err_cm:"):
        deg_cm_accuracy(torch.zeros(3), torch.zeros(2))
    with pytest.raises(ShapeError, match="^syms:"):
        pose_errors(T, T, pts, K, torch.eye(4))


@pytest.mark.parametrize("method", ["exact", "vocap"])
def test_all_pools_the_samples_of_every_object(method):
    """YCB-Video's ALL row pools every sample into one curve; MEAN weights every object alike. 90 samples of
    one object 0.6 cm off, 10 of another 8 cm off (pure shifts: ADD = the shift), diameters 5 and 20 cm."""
    pts = torch.tensor([[0.0, 0, 0], [0.03, 0, 0], [0, 0.03, 0]], dtype=torch.float64)

    def shifted(cm):
        T = pose(None, (0.0, 0.0, 0.6))[None].repeat(len(cm), 1, 1)
        E = T.clone()
        E[:, 0, 3] += torch.tensor(cm, dtype=torch.float64) / 100
        return E, T

    ev = Evaluator(auc_method=method)
    ev.register_object(1, pts, 0.05, name="small")
    ev.register_object(2, pts, 0.20, name="large")
    ev.add(1, 0, *shifted([0.6] * 90), K)
    ev.add(2, 0, *shifted([8.0] * 10), K)
    s = ev.summary()
    pooled = torch.cat([add(*shifted([0.6] * 90), pts), add(*shifted([8.0] * 10), pts)])
    assert s["all"][0]["auc_add(-s)"] == pytest.approx(float(auc(pooled, 0.1, method)))
    assert s["mean"][0]["auc_add(-s)"] == pytest.approx(
        (float(auc(pooled[:90], 0.1, method)) + float(auc(pooled[90:], 0.1, method))) / 2)
    # 0.1d: 0.6 cm < 0.5 cm fails for the small object, 8 cm < 2 cm fails for the large one; 0.05d neither
    assert s["all"][0]["add(-s)_0.1d"] == 0.0 and s["all"][0]["n"] == s["mean"][0]["n"] == 100
    ev.add(1, 0, *shifted([0.4] * 10), K)  # now 10 of 100 small-object samples pass 0.1d
    s = ev.summary()
    assert s["all"][0]["add(-s)_0.1d"] == pytest.approx(100 * 10 / 110)
    assert s["mean"][0]["add(-s)_0.1d"] == pytest.approx((10.0 + 0.0) / 2)
    assert s["all"][0]["mean_trans_cm"] == pytest.approx((90 * 0.6 + 10 * 0.4 + 10 * 8.0) / 110)
    row = next(line for line in ev.format_tables().splitlines() if line.startswith("ALL"))
    assert row.split("|")[-1].strip() == "110"
