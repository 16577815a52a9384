"""Tracking (deepim_warp.tracking): each frame refined from the last, the paper's loss rule, re-initialisation."""

from __future__ import annotations

import importlib.util
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from deepim_warp.checks import ShapeError
from deepim_warp.geometry import euler_to_rotation_matrix
from deepim_warp.refine import refine
from deepim_warp.render import render
from deepim_warp.tracking import Tracker, lost_objects

H, W = 120, 160
K = torch.tensor([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]], dtype=torch.float64)


@pytest.fixture(scope="module")
def video(bundle):
    """Two objects of the demo bundle moving 1 cm and 2 degrees a frame: (meshes, frames, (F, 2, 4, 4) T_gt)."""
    from deepim_warp.training.assets import load_assets

    meshes = load_assets(bundle).meshes[:2]
    F = 5
    T = torch.eye(4, dtype=torch.float64).repeat(F, 2, 1, 1)
    for f in range(F):
        for i, (x, z) in enumerate(((-0.07, 0.5), (0.07, 0.55))):
            T[f, i, :3, :3] = euler_to_rotation_matrix(torch.tensor([0.3 + 0.035 * f, 0.5 * i, 0.2],
                                                                    dtype=torch.float64))
            T[f, i, :3, 3] = torch.tensor([x + 0.01 * f, 0.005 * f, z], dtype=torch.float64)
    out = render(meshes, T.float(), K.float(), (H, W), mesh_ids=torch.tensor([[0, 1]] * F))
    return meshes, out.rgb, T


def test_lost_rule_hand_worked():
    rot = torch.tensor([[1.0, 2.0, 3.0], [20.0, 9.0, 2.0], [0.0, 0.0, 0.0], [12.0, 12.0, 12.0]])
    trans = torch.tensor([[0.5, 1.5, 1.2], [0.1, 0.1, 0.1], [0.9, 1.0, 1.1], [0.0, 0.0, 0.0]])
    count = torch.tensor([3, 5, 3, 2])
    # means: rot 2, 10.33, 0, 12; trans 1.067, 0.1, 1.0, 0; the last window is not full yet
    assert lost_objects(rot, trans, count).tolist() == [True, True, False, False]
    assert lost_objects(rot, trans, count, max_rot_deg=11.0, max_trans_cm=1.1).tolist() == [False] * 4


def test_the_lost_rule_names_inputs_of_the_wrong_shape():
    # a 1-D rot_deg ended in an IndexError; a trans_cm of (1, W) or (B, W') broadcast or was averaged over its own
    # window; a count of (B, 1) broadcast the answer to (B, B), one of (1,) judged every object by the first's;
    # an integer rot_deg came to mean()'s dtype error; a limit of NaN was never exceeded
    rot, count = torch.rand(3, 10), torch.full((3,), 10)
    cases = [((rot[0], rot[0], count), ShapeError, r"^rot_deg: expected shape \(B, window\), got \(10,\)$"),
             ((rot, rot[:, :5], count), ShapeError, r"^trans_cm: expected shape \(3, 10\), got \(3, 5\)$"),
             ((rot, rot[:1], count), ShapeError, r"^trans_cm: expected shape \(3, 10\), got \(1, 10\)$"),
             ((rot, rot, count[:, None]), ShapeError, r"^count: expected shape \(3\), got \(3, 1\)$"),
             ((rot, rot, count[:1]), ShapeError, r"^count: expected shape \(3\), got \(1,\)$"),
             ((rot.long(), rot, count), TypeError, "^rot_deg: expected a floating-point tensor"),
             ((rot, rot, count.float()), TypeError, "^count: expected an integer tensor, got torch.float32$"),
             ((rot, rot, count, float("nan")), ValueError, "^max_rot_deg: expected a number >= 0")]
    for args, error, message in cases:
        with pytest.raises(error, match=message):
            lost_objects(*args)
    assert lost_objects(rot, rot, count, 0.0, math.inf).all()


def test_the_lost_rule_takes_numpy_and_one_element_tensor_limits():
    # the limits' check (Tracker's) refused np.float32(10.0), np.int64(1) and torch.tensor(10.0), which the rule had
    # compared with as numbers
    rot = torch.tensor([[1.0, 2.0, 3.0], [20.0, 9.0, 2.0], [0.0, 0.0, 0.0], [12.0, 12.0, 12.0]])
    trans = torch.tensor([[0.5, 1.5, 1.2], [0.1, 0.1, 0.1], [0.9, 1.0, 1.1], [0.0, 0.0, 0.0]])
    count = torch.tensor([3, 5, 3, 2])
    limits_given = ((np.float32(10.0), np.float64(1.0)), (np.int64(10), np.int32(1)),
                    (torch.tensor(10.0), torch.tensor([1])))
    for limits in limits_given:
        assert lost_objects(rot, trans, count, *limits).tolist() == [True, True, False, False], limits
    for bad in (np.bool_(True), torch.tensor([1.0, 2.0]), torch.tensor(-1.0), np.float32("nan")):
        with pytest.raises(ValueError, match="^max_rot_deg: expected a number >= 0"):
            lost_objects(rot, trans, count, bad)


def test_tracker_refines_each_frame_from_the_last(video, weights):
    meshes, frames, T_gt = video
    pose0 = T_gt[0].clone()
    pose0[:, :3, 3] += torch.tensor([0.01, -0.005, 0.02], dtype=torch.float64)
    tracker = Tracker(meshes, K, pose0, model=weights, iters=2)
    steps = tracker.track(frames, progress=False)
    T = pose0.clone()  # the reference: refine called by hand, frame after frame
    for f, step in enumerate(steps):
        assert step.index == f
        torch.testing.assert_close(step.pose_init, T, atol=1e-9, rtol=0)
        T, res = refine(frames[f], K, meshes, T, iters=2, model=weights, return_history=True)
        torch.testing.assert_close(step.T_co, T.double(), atol=1e-6, rtol=0)
        torch.testing.assert_close(step.rot_update_deg, res.rot_update_deg[-1].float())
        torch.testing.assert_close(step.trans_update_cm, res.trans_update_cm[-1].float())
        assert not step.reinitialised.any() and not step.outside.any()
    assert tracker.frame == len(frames) and tracker.pose.shape == (2, 4, 4)


def test_editing_a_result_or_pose0_leaves_the_tracker_alone(video, weights):
    # TrackFrame.T_co was the tracker's own pose (editing it moved the next frame's start), and a float64 pose0
    # was shared with the caller
    meshes, frames, T_gt = video
    pose0 = T_gt[0].clone()
    tracker = Tracker(meshes, K, pose0, model=weights, iters=1)
    pose0[:, 2, 3] = 9.0
    first = tracker.step(frames[0])
    torch.testing.assert_close(first.pose_init, T_gt[0], atol=0, rtol=0)
    want = first.T_co.clone()
    first.T_co[:, 2, 3] = 500.0
    torch.testing.assert_close(tracker.step(frames[1]).pose_init, want, atol=0, rtol=0)


def test_track_takes_each_frames_K_and_depth(video):
    meshes, frames, T_gt = video
    from deepim_warp.network import DeepIMNet, NetworkConfig

    torch.manual_seed(0)
    net = DeepIMNet(NetworkConfig(use_depth=True, width_mult=0.125, input_size=(64, 64), aux_heads=False))
    with torch.no_grad():
        net.trans_head.weight.normal_(0, 1e-3)
        net.encoder["conv1"].weight[:, 8:].normal_(0, 0.1)  # (zero at the start: depth would not count)
    depth = render(meshes, T_gt.float(), K.float(), (H, W), mesh_ids=torch.tensor([[0, 1]] * len(frames))).depth
    Ks = [K * torch.tensor([[1 + 0.01 * f], [1 + 0.01 * f], [1.0]], dtype=torch.float64) for f in range(len(frames))]
    got = Tracker(meshes, K, T_gt[0], model=net, iters=1).track(frames, progress=False, K=Ks, depth=depth[:, 0])
    by_hand = Tracker(meshes, K, T_gt[0], model=net, iters=1)
    for f, step in enumerate(got):
        torch.testing.assert_close(step.T_co, by_hand.step(frames[f], K=Ks[f], depth=depth[f, 0]).T_co, atol=0, rtol=0)
    plain = Tracker(meshes, K, T_gt[0], model=net, iters=1).track(frames, progress=False, depth=depth[:, 0])
    assert float((plain[-1].T_co - got[-1].T_co).abs().max()) > 1e-6  # the K's were used
    with pytest.raises(ShapeError, match="^depth: expected one entry per frame"):
        Tracker(meshes, K, T_gt[0], model=net, iters=1).track(frames, progress=False, depth=depth[:2, 0])
    with pytest.raises(ShapeError, match="^K: expected one entry per frame, ran out at frame 2"):
        Tracker(meshes, K, T_gt[0], model=net, iters=1).track(iter(frames), progress=False, K=Ks[:2],
                                                               depth=depth[:, 0])


def test_the_bundled_weights_follow_a_moving_object(video):
    meshes, frames, T_gt = video
    pose0 = T_gt[0].clone()
    pose0[:, :3, 3] += torch.tensor([0.01, -0.005, 0.02], dtype=torch.float64)
    steps = Tracker(meshes, K, pose0).track(frames, progress=False)
    tracked = torch.stack([(s.T_co[:, :3, 3] - T_gt[f, :, :3, 3]).norm(dim=-1) for f, s in enumerate(steps)])
    still = torch.stack([(pose0[:, :3, 3] - T_gt[f, :, :3, 3]).norm(dim=-1) for f in range(len(frames))])
    # the objects move 4.1 cm in all; a tracker that follows keeps the error well below a pose left behind
    assert float(tracked.mean()) < 0.5 * float(still.mean()), (tracked, still)


def test_lost_objects_are_reinitialised_at_the_next_frame(video, weights):
    meshes, frames, T_gt = video
    calls = []

    def source(frame, image, lost):
        calls.append((frame, lost.clone()))
        assert torch.equal(torch.as_tensor(image), frames[frame])
        return T_gt[frame].numpy()  # a detector's poses for this frame

    # Every update exceeds 0 cm: lost as soon as a window of 2 frames is full (frames 1, 3: windows restart)
    tracker = Tracker(meshes, K, T_gt[0], model=weights, iters=1, reinit=source, window=2, max_trans_cm=0.0)
    steps = tracker.track(frames, progress=False)
    assert [s.lost.tolist() for s in steps] == [[False, False], [True, True], [False, False], [True, True],
                                                [False, False]]
    assert [s.reinitialised.tolist() for s in steps] == [[False] * 2, [False] * 2, [True] * 2, [False] * 2,
                                                         [True] * 2]
    assert [c[0] for c in calls] == [2, 4] and all(c[1].all() for c in calls)
    torch.testing.assert_close(steps[2].pose_init, T_gt[2])
    torch.testing.assert_close(steps[3].pose_init, steps[2].T_co)  # then on from the refined pose
    # Without a source the object goes on from its pose; its window starts again all the same.
    steps = Tracker(meshes, K, T_gt[0], model=weights, iters=1, window=2, max_trans_cm=0.0).track(frames,
                                                                                                progress=False)
    assert [bool(s.lost[0]) for s in steps] == [False, True, False, True, False]
    assert not any(s.reinitialised.any() for s in steps)


def test_an_object_outside_the_image_is_lost_at_once(video, weights):
    meshes, frames, T_gt = video
    pose0 = T_gt[0].clone()
    pose0[1, :3, 3] = torch.tensor([3.0, 0.0, 0.5], dtype=torch.float64)  # far off to the right
    step = Tracker(meshes, K, pose0, model=weights, iters=1).step(frames[0])
    assert step.outside.tolist() == [False, True] and step.lost.tolist() == [False, True]
    torch.testing.assert_close(step.T_co[1], pose0[1])


def test_a_bad_reinit_pose_is_named_by_its_object(video, weights):
    meshes, frames, T_gt = video
    pose0 = T_gt[0].clone()
    pose0[1, :3, 3] = torch.tensor([3.0, 0.0, 0.5], dtype=torch.float64)  # object 1 outside: lost at once
    bad = T_gt[1].clone()
    bad[1, 3, 3] = 2.0
    bad[1, 0, 3] = float("inf")
    tracker = Tracker(meshes, K, pose0, model=weights, iters=1, reinit=lambda f, im, lost: bad)
    tracker.step(frames[0])
    with pytest.raises(ValueError, match=r"^reinit: .*at index \(1, 0, 3\)"):  # object 1's row, not row 0 of those
        tracker.step(frames[1])
    bad[1, 0, 3] = 0.0
    with pytest.raises(ValueError, match=r"^reinit: .*at batch index \(1,\)"):
        tracker.step(frames[1])


def test_one_object_keeps_the_shape_of_its_pose(video, weights):
    meshes, frames, T_gt = video
    tracker = Tracker(meshes[0], K, T_gt[0, 0].numpy(), model=weights, iters=1,
                      reinit=lambda f, im, lost: T_gt[f, 0], window=1, max_rot_deg=0.0)
    a, b = tracker.step(frames[0]), tracker.step(frames[1])
    assert a.T_co.shape == (4, 4) and a.lost.shape == () and bool(a.lost) and tracker.lost.shape == ()
    assert bool(b.reinitialised)
    torch.testing.assert_close(b.pose_init, T_gt[1, 0])


def test_bad_arguments_name_themselves(video, weights):
    meshes, frames, T_gt = video
    ok = dict(model=weights, iters=1)
    for kw, name in ((dict(window=0), "window"), (dict(window=2.0), "window"),
                     (dict(max_rot_deg=math.nan), "max_rot_deg"), (dict(max_trans_cm=-1.0), "max_trans_cm")):
        with pytest.raises(ValueError, match=f"^{name}:"):
            Tracker(meshes, K, T_gt[0], **ok, **kw)
    with pytest.raises(TypeError, match="^reinit:"):
        Tracker(meshes, K, T_gt[0], reinit=T_gt[1], **ok)
    # iters and K are refine's, checked when the tracker is made (they failed only at the first frame)
    with pytest.raises(ValueError, match="^iters:"):
        Tracker(meshes, K, T_gt[0], model=weights, iters=0)
    for bad_K in (K[:2], -K, K.repeat(3, 1, 1)):
        with pytest.raises(ValueError, match="^K:"):
            Tracker(meshes, bad_K, T_gt[0], **ok)
    with pytest.raises(TypeError, match="^depth:"):
        Tracker(meshes, K, T_gt[0], depth=np.zeros((H, W)), **ok)
    with pytest.raises(ShapeError, match="^pose0:"):
        Tracker(meshes, K, T_gt[0, :, :3], **ok)
    bent = T_gt[0].clone()
    bent[0, :3, :3] *= 1.1
    with pytest.raises(ValueError, match="^pose0:"):
        Tracker(meshes, K, bent, **ok)
    t = Tracker(meshes, K, T_gt[0], reinit=lambda f, im, lost: T_gt[f, :1], window=1, max_trans_cm=0.0, **ok)
    t.step(frames[0])
    with pytest.raises(ShapeError, match="^reinit: expected poses for the 2"):
        t.step(frames[1])
    assert t.frame == 1  # the failed step changed nothing
    with pytest.raises(TypeError, match="^progress: expected a bool, got 'no'$"):
        t.track(frames[1:2], progress="no")  # was taken as True: the bar was drawn
    assert t.frame == 1


@pytest.mark.parametrize("kw, error, message", [
    # refine's settings, model and device, passed on to every step: checked only when the first frame was
    # refined ('no' even ran, as True); the light and obj_idx likewise
    (dict(amp="no"), TypeError, r"^amp: expected a bool, got 'no'$"),
    (dict(cuda_graph=1), TypeError, r"^cuda_graph: expected a bool, got 1$"),
    (dict(layout="NCHW"), ValueError, r"^layout: expected 'auto', 'CHW' or 'HWC', got 'NCHW'$"),
    (dict(K_per="x"), ValueError, r"^K_per: expected 'auto', 'image' or 'object', got 'x'$"),
    (dict(mode="bad"), ValueError, r"^mode: expected None or one of"),
    (dict(profile=[]), TypeError, r"^profile: expected None or a dict"),
    (dict(iters=2.0), TypeError, r"^iters: expected an int >= 1, got 2.0$"),
    (dict(model=3), TypeError, r"^model: expected a DeepIMNet or a path"),
    (dict(model="/no/such/weights.safetensors"), FileNotFoundError, r"^model: no weights file at"),
    (dict(device="mps"), ValueError, r"^device: expected the CPU or a CUDA device, got mps$"),
    (dict(device="tpu"), ValueError, r"^device: expected a torch device such as 'cpu' or 'cuda', got 'tpu'"),
    (dict(foo=1), TypeError, r"^foo: not a Tracker argument, nor one of refine's it passes on \(K_per, amp, "),
    # the light and the object indices, the same for every frame
    (dict(light=3), TypeError, r"^light: expected None or a deepim_warp.render.Light, got int$"),
    (dict(light="per-view rows"), ShapeError, r"^light.direction: expected shape \(3,\) \(shared\) or \(1, 3\)"),
    (dict(obj_idx=torch.tensor([0.5])), TypeError, r"^obj_idx: expected an integer tensor or array"),
    (dict(obj_idx=torch.tensor([7])), ValueError, r"^obj_idx: expected values in \[0, 1\)"),
    (dict(obj_idx=torch.tensor([0, 0])), ShapeError, r"^obj_idx: expected shape \(1\), got \(2,\)$"),
])
def test_refines_settings_are_checked_when_the_tracker_is_made(kw, error, message, weights):
    from deepim_warp.mesh import make_box
    from deepim_warp.render import Light

    if kw.get("light") == "per-view rows":  # three rows for one object
        kw = dict(light=Light(direction=torch.tensor([[0.0, 0.0, 1.0]] * 3)))
    pose = torch.eye(4, dtype=torch.float64)
    pose[2, 3] = 0.5
    with pytest.raises(error, match=message):
        Tracker(make_box(n_points=100), K, pose, **{"model": weights, **kw})
    Tracker(make_box(n_points=100), K, pose, model=weights, amp=np.bool_(False), cuda_graph=False, layout="HWC",
            K_per="image", mode="camera", profile={}, device="cpu", light=Light(ambient=0.3),
            obj_idx=torch.tensor([0]))  # good ones pass


def test_a_source_without_a_pose_leaves_the_object_as_it_is(video, weights):
    meshes, frames, T_gt = video

    def source(frame, image, lost):
        if frame == 2:
            return None  # nothing for this frame
        T = T_gt[frame].clone()
        T[0] = float("nan")  # nothing for object 0
        return T

    steps = Tracker(meshes, K, T_gt[0], model=weights, iters=1, reinit=source, window=1,
                    max_trans_cm=0.0).track(frames, progress=False)
    assert [s.reinitialised.tolist() for s in steps] == [[False, False], [False, True], [False, False],
                                                         [False, True], [False, True]]
    torch.testing.assert_close(steps[1].pose_init[1], T_gt[1, 1])
    torch.testing.assert_close(steps[1].pose_init[0], steps[0].T_co[0])
    torch.testing.assert_close(steps[2].pose_init, steps[1].T_co)


def test_a_lost_object_stays_lost_until_the_source_has_a_pose(video, weights):
    meshes, frames, T_gt = video
    calls = []

    def source(frame, image, lost):  # a detector that runs on frame 3 only
        calls.append(frame)
        return T_gt[frame] if frame == 3 else None

    # Lost after frame 1 (a full window of 2, updates above 0 cm); frame 2 has no pose: still lost, the source is
    # asked again at frame 3 and restarts the objects there (their window afresh: not judged at frame 3).
    steps = Tracker(meshes, K, T_gt[0], model=weights, iters=1, reinit=source, window=2,
                    max_trans_cm=0.0).track(frames, progress=False)
    assert [bool(s.lost[0]) for s in steps] == [False, True, True, False, True]
    assert [s.reinitialised.tolist() for s in steps] == [[False] * 2] * 3 + [[True] * 2, [False] * 2]
    assert calls == [2, 3]
    torch.testing.assert_close(steps[2].pose_init, steps[1].T_co)
    torch.testing.assert_close(steps[3].pose_init, T_gt[3])


def _track_benchmark():
    spec = importlib.util.spec_from_file_location("track_benchmark",
                                                  Path(__file__).parents[1] / "benchmarks" / "track.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("extra, message", [
    (["--iters", "0"], "--iters: expected an int >= 1 (or none: as the weights were trained), got 0"),
    (["--sequences", "0"], "--sequences: expected an int >= 1, got 0"),
    (["--frames", "0"], "--frames: expected an int >= 1, got 0"),
    (["--size", "480,640"], "--size: expected HxW, two ints >= 1 (480x640), got '480,640'"),
    (["--size", "0x64"], "--size: expected HxW, two ints >= 1 (480x640), got '0x64'"),
])
def test_the_tracking_benchmark_names_a_bad_argument_before_it_runs(monkeypatch, extra, message):
    bench = _track_benchmark()

    def run(*args, **kwargs):
        raise AssertionError("the benchmark started with a bad argument")

    monkeypatch.setattr(bench, "load_assets", run)
    monkeypatch.setattr(sys, "argv", ["track.py", "--device", "cpu", *extra])
    with pytest.raises(SystemExit, match=f"^{re.escape(message)}$"):
        bench.main()
