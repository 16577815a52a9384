"""The unrolled training loop on CPU with the tiny preset: end to end, resume, DDP, NaN detection, configs, CLI."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import signal
import socket
import time

import pytest
import torch
import torch.multiprocessing as mp
from deepim_warp.training import train as train_mod
from deepim_warp.training.config import (
    PRESETS,
    TrainConfig,
    field_docs,
    flat_fields,
    h100_20min,
    preset,
    replace_path,
    tiny,
)
from deepim_warp.training.curves import CURVES_NAME
from deepim_warp.training.train import (
    CHECKPOINT_NAME,
    LOG_NAME,
    MODEL_NAME,
    PHASES,
    SNAPSHOT_AUX_NAME,
    SNAPSHOT_NAME,
    NonFiniteLossError,
    export_weights,
    load_checkpoint,
    load_snapshot,
    train,
)
from PIL import Image
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from deepim_warp.cli import main
from deepim_warp.network import DeepIMNet, load_model, save_model, trained_iterations

LOSS_KEYS = ("loss", "pose", "flow", "mask", "pose_init", "pose_it0", "pose_it1")


def _cfg(tmp_path, name: str, **kw) -> TrainConfig:
    return dataclasses.replace(tiny(), out_dir=str(tmp_path / name), **kw)


def _rows(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# --------------------------------------------------------------------------------------------------------------
# the loop


def test_two_steps_end_to_end(tmp_path, bundle):
    cfg = _cfg(tmp_path, "run", total_steps=2)
    res = train(cfg, device="cpu", assets_path=bundle, progress=False)
    assert res.finished and res.step == 2 and res.stop_reason is None
    out = tmp_path / "run"

    rows = _rows(out / LOG_NAME)
    assert [int(r["step"]) for r in rows] == [1, 2]
    for r in rows:
        for k in (*LOSS_KEYS, "samples_per_s", "sample_iters_per_s", "step_ms", "profiled_step_ms"):
            assert math.isfinite(float(r[k])), k
        assert float(r["loss"]) > 0 and float(r["pose"]) > 0 and float(r["samples_per_s"]) > 0
        shares = [float(r[f"share_{p}"]) for p in PHASES]
        assert all(0 <= s <= 1 for s in shares) and sum(shares) == pytest.approx(1.0, abs=1e-6)
        assert float(r["share_render"]) > 0  # the crop render is timed

    assert TrainConfig.from_json(out / "config.json") == cfg
    with Image.open(out / CURVES_NAME) as img:  # the learning curves are drawn with the checkpoint
        assert img.size[0] > 0
    ckpt = load_checkpoint(out / CHECKPOINT_NAME)
    assert ckpt["step"] == 2 and ckpt["config"] == cfg and len(ckpt["rng"]) == 1

    # The export drops the auxiliary heads and keeps every other weight exactly (float32 fits the budget).
    exported = load_model(out / MODEL_NAME)
    assert not exported.config.aux_heads and res.export_path == out / MODEL_NAME
    assert (exported.delta_mode, exported.zoom_lambda) == (cfg.delta_mode, cfg.zoom_lambda)  # refine() uses them
    trained = res.model.state_dict()
    for k, v in exported.state_dict().items():
        assert torch.equal(v, trained[k].cpu()), k
    # ... and training moved them away from the initialisation of that seed.
    torch.manual_seed(cfg.seed)
    init = DeepIMNet(cfg.network).state_dict()
    assert any(not torch.equal(init[k], trained[k]) for k in init)


def test_depth_variant_trains_on_the_scene_depth_relative_to_the_pose(tmp_path, bundle, monkeypatch):
    cfg = replace_path(_cfg(tmp_path, "depth", total_steps=2), "network.use_depth", True)
    seen = []
    make_input = DeepIMNet.make_input

    def spy(self, parts, dtype=None):
        seen.append([p.detach().clone() for p in parts])
        return make_input(self, parts, dtype)

    monkeypatch.setattr(DeepIMNet, "make_input", spy)
    res = train(cfg, device="cpu", assets_path=bundle, progress=False)
    assert res.finished and res.step == 2
    assert len(seen) == 2 * cfg.train_iter and all(len(p) == 6 for p in seen)
    for parts in seen:
        d_rend, d_obs, rend_mask = parts[4], parts[5], parts[3]
        # rendered depth minus t_z: nonzero exactly on the rendered mask, within the object's extent of 0
        assert torch.equal(d_rend != 0, rend_mask > 0)
        assert d_rend.abs().max() < 0.5
        assert (d_obs != 0).float().mean() > 0.1  # the observed scene depth in the crop (0 on the background)
    exported = load_model(tmp_path / "depth" / MODEL_NAME)
    assert exported.config.use_depth and exported.config.in_channels == 10


def test_symmetric_objects_train_against_the_target_closest_to_the_rendered_pose(tmp_path, sym_bundle, monkeypatch):
    """The demo bundle with 36 turns about z given to one object: each iteration's flow target and pose loss
    take one target, the equivalent pose closest to the rendered one (paper 4.5), checked by brute force over
    the turns in float64."""
    sym_path, _, turned = sym_bundle
    calls = []
    closest = train_mod.closest_target
    monkeypatch.setattr(train_mod, "closest_target", lambda *a: calls.append((a, closest(*a))) or calls[-1][1])
    losses = []
    loss = train_mod.deepim_loss
    monkeypatch.setattr(train_mod, "deepim_loss", lambda *a, **kw: losses.append((a, kw)) or loss(*a, **kw))
    flows = []
    flow = train_mod.flow_target
    monkeypatch.setattr(train_mod, "flow_target", lambda *a, **kw: flows.append(a[3]) or flow(*a, **kw))
    cfg = _cfg(tmp_path, "sym", total_steps=1)
    res = train(cfg, device="cpu", assets_path=sym_path, progress=False)
    assert res.finished and len(calls) == len(losses) == len(flows) == cfg.train_iter
    eye = torch.eye(4).expand(36, 4, 4)
    for ((T, T_gt, points, sets), chosen), (args, kw), T_flow in zip(calls, losses, flows, strict=True):
        assert sets.shape == (cfg.batch_size, 36, 4, 4)
        assert all(torch.equal(x, eye) or torch.equal(x, turned) for x in sets)  # its mesh's turns, or identities
        assert "symmetries" not in kw and torch.equal(args[1], chosen) and torch.equal(T_flow, chosen)
        P = points.double()
        for b in range(cfg.batch_size):  # brute force: mean squared distance of the points to the rendered pose's
            cand = T_gt[b].double() @ sets[b].double()  # (36, 4, 4)
            X = P[b] @ T[b, :3, :3].double().T + T[b, :3, 3].double()
            Xc = torch.einsum("nj,kij->kni", P[b], cand[:, :3, :3]) + cand[:, None, :3, 3]
            d = ((Xc - X) ** 2).sum(-1).mean(-1)
            near = d <= d.min() * (1 + 1e-4) + 1e-12  # ties (identical sets) may go either way
            assert any(torch.allclose(chosen[b].double(), cand[k], atol=1e-5) for k in near.nonzero()[:, 0]), b


@pytest.mark.filterwarnings("ignore::deepim_warp.training.assets.AssetSourceWarning")  # no photos, no colours
def test_two_steps_on_a_bundle_of_your_own_meshes_only(tmp_path, cpu_warp, user_mesh_files):
    from deepim_warp.training.assets import pack_assets

    bundle = tmp_path / "mine.npz"
    pack_assets(bundle, objects=(), meshes=user_mesh_files, mesh_units="mm", faces=500, backgrounds=(), progress=False)
    cfg = _cfg(tmp_path, "run", total_steps=2)
    res = train(cfg, device="cpu", assets_path=bundle, progress=False)
    assert res.finished and res.step == 2
    assert load_checkpoint(tmp_path / "run" / CHECKPOINT_NAME)["step"] == 2
    rows = _rows(tmp_path / "run" / LOG_NAME)
    assert [int(r["step"]) for r in rows] == [1, 2]
    assert all(math.isfinite(float(r[k])) for r in rows for k in LOSS_KEYS) and float(rows[0]["pose"]) > 0


@pytest.mark.filterwarnings("ignore::deepim_warp.training.assets.AssetSourceWarning")  # no photos, no colours
def test_a_bundle_without_the_objects_to_draw_is_refused_before_the_run_starts(tmp_path, cpu_warp, user_mesh_files,
                                                                               capsys):
    from deepim_warp.training.assets import pack_assets
    from deepim_warp.training.synth import MissingObjectsError

    held_out = tmp_path / "held_out.npz"  # your meshes, all packed as unseen: nothing to train on
    pack_assets(held_out, objects=(), meshes=user_mesh_files, mesh_units="mm", faces=500, mesh_split="unseen",
                backgrounds=(), progress=False)
    with pytest.raises(MissingObjectsError, match=r"^config\.split: .*no 'train' objects \(it has 0 train and 2"):
        train(_cfg(tmp_path, "run"), device="cpu", assets_path=held_out, progress=False)
    assert not (tmp_path / "run").exists()
    with pytest.raises(SystemExit, match=r"^deepim-warp train: synth\.target_names: \['nut'\] are not in the "
                                         r"bundle .*user/bracket, user/knob"):
        main(["train", "--preset", "tiny", "--out-dir", str(tmp_path / "cli"), "--device", "cpu", "--no-progress",
              "--assets", str(held_out), "--synth.split", "unseen", "--synth.target-names", "nut"])
    assert not (tmp_path / "cli").exists()


def test_separate_regressor_is_rejected_by_name():
    with pytest.raises(ValueError, match="network.regressor"):
        replace_path(replace_path(tiny(), "network.num_objects", 3), "network.regressor", "separate")


def test_resume_continues_with_identical_next_step(tmp_path, bundle):
    cfg = _cfg(tmp_path, "a", total_steps=3)
    full = train(cfg, device="cpu", assets_path=bundle, progress=False)

    cfg_b = replace_path(cfg, "out_dir", str(tmp_path / "b"))
    first = train(cfg_b, device="cpu", assets_path=bundle, progress=False, max_steps=2)
    assert first.stop_reason == "max_steps" and first.step == 2 and not first.finished
    assert load_checkpoint(tmp_path / "b" / CHECKPOINT_NAME)["step"] == 2
    assert not (tmp_path / "b" / MODEL_NAME).exists()

    with pytest.raises(FileExistsError, match="resume"):
        train(cfg_b, device="cpu", assets_path=bundle, progress=False)

    rest = train(cfg_b, device="cpu", assets_path=bundle, progress=False, resume=True)
    assert rest.finished and [r["step"] for r in rest.rows] == [3]
    for k in LOSS_KEYS:
        assert rest.rows[0][k] == full.rows[2][k], k  # bit-identical next-step losses
    log_a, log_b = _rows(tmp_path / "a" / LOG_NAME), _rows(tmp_path / "b" / LOG_NAME)
    assert [r["step"] for r in log_b] == ["1", "2", "3"]
    for ra, rb in zip(log_a, log_b, strict=True):
        assert all(ra[k] == rb[k] for k in LOSS_KEYS)
    sa, sb = full.model.state_dict(), rest.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_conv1_space_to_depth_trains_the_same_network(tmp_path, bundle):
    direct = train(_cfg(tmp_path, "a", total_steps=2), device="cpu", assets_path=bundle, progress=False)
    s2d = train(_cfg(tmp_path, "b", total_steps=2, conv1_space_to_depth=True), device="cpu", assets_path=bundle,
                progress=False)
    assert s2d.model.conv1_space_to_depth and not direct.model.conv1_space_to_depth
    for ra, rb in zip(direct.rows, s2d.rows, strict=True):  # the same sums, rounded in another order
        for k in LOSS_KEYS:
            assert math.isclose(ra[k], rb[k], rel_tol=1e-4, abs_tol=1e-6), k
    sa, sb = direct.model.state_dict(), s2d.model.state_dict()
    for k in sa:
        torch.testing.assert_close(sb[k], sa[k], rtol=1e-3, atol=1e-5)
    with pytest.raises(TypeError, match="conv1_space_to_depth"):
        replace_path(tiny(), "conv1_space_to_depth", 1)


def test_warm_restart_from_the_portable_snapshot(tmp_path, bundle):
    cfg = _cfg(tmp_path, "run", total_steps=3)
    first = train(cfg, device="cpu", assets_path=bundle, progress=False, max_steps=2)
    run = tmp_path / "run"
    snap = load_snapshot(run)
    assert snap["step"] == 2 and snap["config"] == cfg
    for k, v in first.model.state_dict().items():  # all weights, aux heads included, rounded to bfloat16
        assert torch.equal(snap["model"][k], v.to(torch.bfloat16).float()), k
    assert load_model(run / SNAPSHOT_NAME).config.input_size == (64, 64)  # also a weights file for refine()

    (run / CHECKPOINT_NAME).unlink()  # as on a fresh machine that only received the snapshot
    with pytest.raises(FileExistsError, match="resume"):
        train(cfg, device="cpu", assets_path=bundle, progress=False)
    with pytest.warns(UserWarning, match="warm restart from the snapshot of step 2"):
        rest = train(cfg, device="cpu", assets_path=bundle, progress=False, resume=True)
    assert rest.finished and [r["step"] for r in rest.rows] == [3]
    assert load_checkpoint(run / CHECKPOINT_NAME)["step"] == 3


def _warm_restarted(tmp_path, bundle, name: str, **kw):
    """A run stopped at step 2 whose checkpoint is gone (only the snapshot travelled), copied to ``name``."""
    cfg = _cfg(tmp_path, "base", **kw)
    train(cfg, device="cpu", assets_path=bundle, progress=False, max_steps=2)
    (tmp_path / "base" / CHECKPOINT_NAME).unlink()
    shutil.copytree(tmp_path / "base", tmp_path / name)
    return cfg, replace_path(cfg, "out_dir", str(tmp_path / name))


@pytest.mark.filterwarnings(r"ignore:config. resuming .* changed fields \['out_dir'\]:UserWarning")
def test_resume_inside_the_re_warm_window_of_a_warm_restart_keeps_re_warming(tmp_path, bundle):
    # Warm restart at step 2 (lr re-warmed over 4 steps), a checkpoint at 4, an exact resume from it: step 5's lr
    # (and every loss) is the uninterrupted warm-restarted run's, the re-warm factor 3/4 included.
    cfg, chunked = _warm_restarted(tmp_path, bundle, "chunked", total_steps=8, warmup_steps=4, checkpoint_interval=2)
    with pytest.warns(UserWarning, match="warm restart"):
        full = train(cfg, device="cpu", assets_path=bundle, progress=False, resume=True, max_steps=5)
    with pytest.warns(UserWarning, match="warm restart"):
        a = train(chunked, device="cpu", assets_path=bundle, progress=False, resume=True, max_steps=4)
    assert load_checkpoint(tmp_path / "chunked" / CHECKPOINT_NAME)["restart_step"] == 2
    b = train(chunked, device="cpu", assets_path=bundle, progress=False, resume=True, max_steps=5)
    rows = a.rows + b.rows
    assert [r["step"] for r in rows] == [r["step"] for r in full.rows] == [3, 4, 5]
    for ra, rb in zip(full.rows, rows, strict=True):
        assert ra["lr"] == rb["lr"] and all(ra[k] == rb[k] for k in LOSS_KEYS), ra["step"]
    assert rows[-1]["lr"] == pytest.approx(cfg.lr_at(4) * 3 / 4)

    # A checkpoint written before restart_step was recorded reads as a run without a warm restart.
    path = tmp_path / "chunked" / CHECKPOINT_NAME
    old = torch.load(path, weights_only=True)
    del old["restart_step"], old["interval"]
    torch.save(old, path)
    ckpt = load_checkpoint(path)
    assert ckpt["restart_step"] is None and ckpt["interval"]["steps"] == 0
    assert train(chunked, device="cpu", assets_path=bundle, progress=False, resume=True, max_steps=5).step == 5


def test_snapshot_refines_with_the_runs_update_zoom_and_iterations(tmp_path, bundle):
    cfg = _cfg(tmp_path, "run", total_steps=1, delta_mode="camera", zoom_lambda=1.2, train_iter=3)
    train(cfg, device="cpu", assets_path=bundle, progress=False)
    run = tmp_path / "run"
    for name in (MODEL_NAME, SNAPSHOT_NAME):  # the snapshot is a weights file as the export is
        net = load_model(run / name)
        assert (net.delta_mode, net.zoom_lambda, trained_iterations(run / name)) == ("camera", 1.2, 3), name


def test_snapshot_files_of_two_steps_are_refused(tmp_path, bundle, monkeypatch):
    # A kill between the snapshot's two writes at step 2 (save_file writes the aux file, the second): step 2's
    # weights beside step 1's aux file and step.
    real, calls = train_mod.save_file, []

    def killed_on_the_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed")
        return real(*args, **kwargs)

    monkeypatch.setattr(train_mod, "save_file", killed_on_the_second)
    cfg = _cfg(tmp_path, "run", total_steps=2, checkpoint_interval=1)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, device="cpu", assets_path=bundle, progress=False)
    monkeypatch.undo()
    run = tmp_path / "run"
    assert load_checkpoint(run / CHECKPOINT_NAME)["step"] == 2
    with pytest.raises(ValueError, match=r"records step 1.*of step 2.*resume from checkpoint\.pt"):
        load_snapshot(run)
    (run / CHECKPOINT_NAME).unlink()  # a fresh machine with only the snapshot: no warm restart from a mixed pair
    with pytest.raises(ValueError, match=r"records step 1.*of a later step"):
        train(cfg, device="cpu", assets_path=bundle, progress=False, resume=True)

    # A snapshot written before the aux file recorded its main file's digest loads unchecked.
    aux = run / SNAPSHOT_AUX_NAME
    with safe_open(str(aux), framework="pt") as f:
        meta = f.metadata()
    del meta["main_sha256"]
    save_file(load_file(str(aux)), str(aux), metadata=meta)
    assert load_snapshot(run)["step"] == 1


def test_a_stop_inside_a_log_interval_logs_the_whole_interval_after_resume(tmp_path, bundle):
    # One row per 4 steps; the first chunk stops at step 3 (a checkpoint at 2, the stop's at 3): the row at
    # step 4 averages steps 1 to 4, as the uninterrupted run's.
    full = train(_cfg(tmp_path, "full", total_steps=4, log_interval=4), device="cpu", assets_path=bundle,
                 progress=False)
    cfg = _cfg(tmp_path, "chunk", total_steps=4, log_interval=4)
    first = train(cfg, device="cpu", assets_path=bundle, progress=False, max_steps=3)
    assert first.rows == [] and load_checkpoint(tmp_path / "chunk" / CHECKPOINT_NAME)["interval"]["steps"] == 3
    rest = train(cfg, device="cpu", assets_path=bundle, progress=False, resume=True)
    assert [r["step"] for r in full.rows] == [r["step"] for r in rest.rows] == [4]
    assert all(rest.rows[0][k] == full.rows[0][k] for k in LOSS_KEYS)
    assert rest.rows[0]["samples_per_s"] > 0 and rest.rows[0]["step_ms"] > 0
    log_full, log_chunk = _rows(tmp_path / "full" / LOG_NAME), _rows(tmp_path / "chunk" / LOG_NAME)
    assert [[r[k] for k in LOSS_KEYS] for r in log_full] == [[r[k] for k in LOSS_KEYS] for r in log_chunk]


def test_resume_with_another_train_iter_keeps_the_earlier_log_rows(tmp_path, bundle):
    cfg = _cfg(tmp_path, "run", total_steps=3)
    train(cfg, device="cpu", assets_path=bundle, progress=False, max_steps=2)
    before = _rows(tmp_path / "run" / LOG_NAME)
    with pytest.warns(UserWarning) as record:
        train(replace_path(cfg, "train_iter", 3), device="cpu", assets_path=bundle, progress=False, resume=True)
    assert any("added ['pose_it2']" in str(w.message) and "kept" in str(w.message) for w in record)
    after = _rows(tmp_path / "run" / LOG_NAME)
    assert [r["step"] for r in after] == ["1", "2", "3"]
    for old, new in zip(before, after[:2], strict=True):  # the earlier rows, an empty cell for pose_it2
        assert new["pose_it2"] == "" and all(new[k] == old[k] for k in old)
    assert after[2]["pose_it2"] != ""

    # Fewer iterations: the dropped column's values go, the others stay.
    with pytest.warns(UserWarning, match=r"dropped \['pose_it1', 'pose_it2'\]"):
        train_mod._prepare_log(tmp_path / "run" / LOG_NAME, train_mod._log_columns(replace_path(cfg, "train_iter", 1)),
                               keep_until=3)
    short = _rows(tmp_path / "run" / LOG_NAME)
    assert [r["pose_it0"] for r in short] == [r["pose_it0"] for r in after] and "pose_it1" not in short[0]


def test_export_false_never_exports_even_with_an_export_path(tmp_path, bundle):
    target = tmp_path / "w.safetensors"
    res = train(_cfg(tmp_path, "run", total_steps=1), device="cpu", assets_path=bundle, progress=False,
                export=False, export_path=target)
    assert res.finished and res.export_path is None and not target.exists()
    assert not (tmp_path / "run" / MODEL_NAME).exists()


def test_init_weights_fine_tunes_from_an_exported_file(tmp_path, bundle):
    cfg = _cfg(tmp_path, "ft", total_steps=2)
    torch.manual_seed(123)  # not the run's seed: the file's weights differ from the run's own initialisation
    source = DeepIMNet(dataclasses.replace(cfg.network, aux_heads=False))
    path = save_model(source, tmp_path / "start.safetensors")
    cfg = replace_path(cfg, "init_weights", str(path))

    start = train(cfg, device="cpu", assets_path=bundle, progress=False, max_steps=0)
    torch.manual_seed(cfg.seed)
    fresh = DeepIMNet(cfg.network).state_dict()
    got, want = start.model.state_dict(), source.state_dict()
    assert set(got) - set(want) and all(k.startswith("aux.") for k in set(got) - set(want))
    for k, v in got.items():  # the file's weights exactly; the aux heads it lacks from the seed's initialisation
        assert torch.equal(v, want[k] if k in want else fresh[k]), k

    path.unlink()  # a resumed run continues from its checkpoint and never reads the file again
    rest = train(cfg, device="cpu", assets_path=bundle, progress=False, resume=True)
    assert rest.finished and rest.step == 2


def test_init_weights_from_a_snapshot_continues_its_auxiliary_heads(tmp_path, bundle):
    first = train(_cfg(tmp_path, "old", total_steps=2), device="cpu", assets_path=bundle, progress=False)
    snap = tmp_path / "old" / SNAPSHOT_NAME
    cfg = replace_path(_cfg(tmp_path, "ft", total_steps=2, seed=99), "init_weights", str(snap))
    start = train(cfg, device="cpu", assets_path=bundle, progress=False, max_steps=0)
    got, old = start.model.state_dict(), first.model.state_dict()
    assert any(k.startswith("aux.") for k in got)
    for k, v in got.items():  # every tensor, the aux heads included, is the snapshot's (bfloat16-rounded)
        assert torch.equal(v, old[k].to(torch.bfloat16).float()), k

    alone = tmp_path / "alone"  # a snapshot copied without its aux file: the aux heads start afresh
    alone.mkdir()
    (alone / SNAPSHOT_NAME).write_bytes(snap.read_bytes())
    cfg = replace_path(_cfg(tmp_path, "ft2", total_steps=2, seed=99), "init_weights", str(alone / SNAPSHOT_NAME))
    fresh = train(cfg, device="cpu", assets_path=bundle, progress=False, max_steps=0).model.state_dict()
    aux = [k for k in fresh if k.startswith("aux.") and k.endswith("weight")]
    assert aux and not any(torch.equal(fresh[k], old[k].to(torch.bfloat16).float()) for k in aux)

    aux_file = snap.parent / SNAPSHOT_AUX_NAME  # aux heads of another shape beside a fitting main file
    with safe_open(str(aux_file), framework="pt") as f:
        meta = f.metadata()
    tensors = load_file(str(aux_file))
    name = sorted(tensors)[0]
    tensors[name] = torch.zeros(3, *tensors[name].shape, dtype=tensors[name].dtype)
    save_file(tensors, str(alone / SNAPSHOT_AUX_NAME), metadata=meta)
    cfg = replace_path(cfg, "out_dir", str(tmp_path / "ft3"))
    with pytest.raises(ValueError, match=r"init_weights: the auxiliary heads .* do not fit"):
        train(cfg, device="cpu", assets_path=bundle, progress=False, max_steps=0)


def test_init_weights_of_another_network_or_no_file_is_named(tmp_path, bundle):
    cfg = _cfg(tmp_path, "ft")
    other = save_model(DeepIMNet(dataclasses.replace(cfg.network, width_mult=cfg.network.width_mult * 2)),
                       tmp_path / "wide.safetensors")
    with pytest.raises(ValueError, match=r"init_weights: .*width_mult"):
        train(replace_path(cfg, "init_weights", str(other)), device="cpu", assets_path=bundle, progress=False)
    with pytest.raises(FileNotFoundError, match="init_weights: no weights file"):
        train(replace_path(cfg, "init_weights", str(tmp_path / "none.safetensors")), device="cpu",
              assets_path=bundle, progress=False)
    with pytest.raises(ValueError, match="init_weights"):
        replace_path(cfg, "init_weights", "")


def test_max_minutes_checkpoints_and_stops(tmp_path, bundle):
    cfg = _cfg(tmp_path, "run", total_steps=50, checkpoint_interval=100)
    res = train(cfg, device="cpu", assets_path=bundle, progress=False, max_minutes=0.001)
    assert res.stop_reason == "max_minutes" and res.step == 1 and not res.finished
    assert load_checkpoint(tmp_path / "run" / CHECKPOINT_NAME)["step"] == 1
    more = train(cfg, device="cpu", assets_path=bundle, progress=False, resume=True, max_steps=2)
    assert more.step == 2 and more.stop_reason == "max_steps"


def _poison_second_step(monkeypatch) -> list:
    """Make the second synthesised batch's observed images NaN; returns the list that counts the batches."""
    real, calls = train_mod.synthesize, []

    def poisoned(*args, **kwargs):
        batch = real(*args, **kwargs)
        calls.append(1)
        if len(calls) == 2:
            batch.image = torch.full_like(batch.image, float("nan"))
        return batch

    monkeypatch.setattr(train_mod, "synthesize", poisoned)
    return calls


def test_nan_loss_is_reported_with_its_step_and_nothing_corrupt_is_saved(tmp_path, bundle, monkeypatch):
    _poison_second_step(monkeypatch)
    cfg = _cfg(tmp_path, "run", total_steps=4, checkpoint_interval=1)
    with pytest.raises(NonFiniteLossError, match="step 2, iteration 0") as info:
        train(cfg, device="cpu", assets_path=bundle, progress=False)
    assert info.value.step == 2 and info.value.iteration == 0
    ckpt = load_checkpoint(tmp_path / "run" / CHECKPOINT_NAME)
    assert ckpt["step"] == 1
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values())
    assert [r["step"] for r in _rows(tmp_path / "run" / LOG_NAME)] == ["1"]
    assert not (tmp_path / "run" / MODEL_NAME).exists()


def _adam_spy(calls: list, seen: list):
    """A fused ``Adam.step`` that records (the step, its ``found_inf``, whether every parameter stayed as it was)."""
    real_step = torch.optim.Adam.step

    def spy(self, *args, **kwargs):
        assert self.defaults["fused"] is True
        before = [p.detach().clone() for g in self.param_groups for p in g["params"]]
        out = real_step(self, *args, **kwargs)
        after = [p.detach() for g in self.param_groups for p in g["params"]]
        seen.append((len(calls), float(self.found_inf), all(torch.equal(x, y) for x, y in zip(before, after))))
        return out
    return spy


def test_nan_loss_with_fused_adam_skips_the_update_on_the_device(tmp_path, bundle, monkeypatch):
    # The CUDA path, forced on the CPU: fused Adam gets each iteration's flag as found_inf (no host read), so a
    # non-finite update leaves every parameter as it was, and the step raises at its end for its first bad
    # iteration.
    monkeypatch.setattr(train_mod, "_fused_adam", lambda device: True)
    calls, seen = _poison_second_step(monkeypatch), []
    monkeypatch.setattr(torch.optim.Adam, "step", _adam_spy(calls, seen))
    cfg = _cfg(tmp_path, "run", total_steps=4, checkpoint_interval=1)
    with pytest.raises(NonFiniteLossError, match="step 2, iteration 0") as info:
        train(cfg, device="cpu", assets_path=bundle, progress=False)
    assert info.value.terms["quat_nonfinite"] > 0
    n = cfg.train_iter
    assert seen[:n] == [(1, 0.0, False)] * n  # step 1: applied
    assert seen[n:] == [(2, 1.0, True)] * n  # step 2: every update skipped
    ckpt = load_checkpoint(tmp_path / "run" / CHECKPOINT_NAME)
    assert ckpt["step"] == 1 and all(torch.isfinite(v).all() for v in ckpt["model"].values())
    assert [r["step"] for r in _rows(tmp_path / "run" / LOG_NAME)] == ["1"]


def test_nan_loss_is_reported_with_its_own_step_when_read_a_step_late(tmp_path, bundle, monkeypatch):
    # Fused Adam (the CUDA path, forced on the CPU) and no checkpoint or log row to read the losses sooner:
    # step 2's are read while step 3 is queued; the error still names step 2, whose updates were all skipped,
    # and nothing is written.
    monkeypatch.setattr(train_mod, "_fused_adam", lambda device: True)
    calls, seen = _poison_second_step(monkeypatch), []
    monkeypatch.setattr(torch.optim.Adam, "step", _adam_spy(calls, seen))
    cfg = _cfg(tmp_path, "run", total_steps=6, checkpoint_interval=100, log_interval=100)
    with pytest.raises(NonFiniteLossError, match="step 2, iteration 0") as info:
        train(cfg, device="cpu", assets_path=bundle, progress=False)
    assert info.value.step == 2
    n = cfg.train_iter
    assert seen[n:2 * n] == [(2, 1.0, True)] * n  # step 2: every update skipped
    assert len(calls) == 3 and seen[2 * n:] == [(3, 0.0, False)] * n  # step 3 ran before the read
    assert not (tmp_path / "run" / CHECKPOINT_NAME).exists() and _rows(tmp_path / "run" / LOG_NAME) == []


def test_losses_read_a_step_late_log_the_same_rows(tmp_path, bundle):
    # The log rows' loss terms are the steps' own, whatever the read order: the same seed with a log row every
    # step (each step read at once) and every 3 steps (read a step late, then the rest at the row) agree.
    a = train(_cfg(tmp_path, "a", total_steps=6, log_interval=1), device="cpu", assets_path=bundle, progress=False)
    b = train(_cfg(tmp_path, "b", total_steps=6, log_interval=3), device="cpu", assets_path=bundle, progress=False)
    keys = ["loss", "pose", "flow", "mask", "pose_init"]
    for rows, k in ((b.rows[0], slice(0, 3)), (b.rows[1], slice(3, 6))):
        for key in keys:
            assert rows[key] == pytest.approx(sum(r[key] for r in a.rows[k]) / 3, rel=1e-6), key


def test_a_cuda_step_never_waits_for_the_gpu(cuda_device, cuda_sync_sites, tmp_path, monkeypatch):
    # torch's sync debug mode flags the operations that make the host wait for the GPU: a step (synthesis,
    # four iterations, their updates) should make none; its losses are read by the loop, a step later.
    real, sites = train_mod._step, []

    def counted(state, step, timer):
        with cuda_sync_sites() as found:
            try:
                return real(state, step, timer)
            finally:
                sites.append(found)

    monkeypatch.setattr(train_mod, "_step", counted)
    cfg = _cfg(tmp_path, "run", total_steps=3, log_interval=100)
    train(cfg, device=cuda_device, progress=False)
    assert len(sites) == 3
    for i, found in enumerate(sites[1:], 2):  # the first step warms up (kernels compiled, caches filled)
        report = f"step {i}:\n" + "\n".join(found)
        assert found == [], report


def _ddp_worker(rank: int, world: int, port: int, out_dir: str, bundle: str) -> None:
    _ddp_env(rank, world, port)
    real = train_mod.synthesize
    seen = []

    def recording(*args, **kwargs):
        batch = real(*args, **kwargs)
        seen.append(batch.T_gt.clone())
        return batch

    train_mod.synthesize = recording
    cfg = dataclasses.replace(tiny(), out_dir=out_dir, total_steps=2)
    res = train(cfg, device="cpu", assets_path=bundle, progress=False)
    torch.save({"state": {k: v.clone() for k, v in res.model.state_dict().items()}, "T_gt": seen[0],
                "rows": len(res.rows)}, os.path.join(out_dir, f"rank{rank}.pt"))


def _spawn_two(worker, tmp_path, bundle):
    """Run ``worker(rank, 2, port, out_dir, bundle)`` in two processes on a free local port; returns out_dir."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "ddp"
    out.mkdir()
    mp.spawn(worker, args=(2, port, str(out), bundle), nprocs=2, join=True)
    return out


def _ddp_env(rank: int, world: int, port: int) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)  # two processes on a small CI machine


def test_ddp_two_process_gloo_keeps_weights_identical(tmp_path, bundle):
    out = _spawn_two(_ddp_worker, tmp_path, bundle)
    r0, r1 = torch.load(out / "rank0.pt"), torch.load(out / "rank1.pt")
    assert all(torch.equal(r0["state"][k], r1["state"][k]) for k in r0["state"])
    assert not torch.equal(r0["T_gt"], r1["T_gt"])  # each rank synthesises its own scenes
    assert r0["rows"] == 2 and r1["rows"] == 0  # only rank 0 logs
    ckpt = load_checkpoint(out / CHECKPOINT_NAME)
    assert ckpt["world_size"] == 2 and len(ckpt["rng"]) == 2
    assert not torch.equal(ckpt["rng"][0]["synth"], ckpt["rng"][1]["synth"])
    assert [r["step"] for r in _rows(out / LOG_NAME)] == ["1", "2"]


def _ddp_stop_worker(rank: int, world: int, port: int, out_dir: str, bundle: str) -> None:
    # Rank 1 is the slow one (0.2 s more a step) and gets SIGTERM during its second step.
    _ddp_env(rank, world, port)
    steps = []

    def on_step():
        steps.append(1)
        if rank == 1:
            time.sleep(0.2)
            if len(steps) == 2:
                os.kill(os.getpid(), signal.SIGTERM)

    cfg = dataclasses.replace(tiny(), out_dir=out_dir, total_steps=50, time_budget_minutes=30.0,
                              checkpoint_interval=100)  # no checkpoint (it reads the agreement) before the end
    res = train(cfg, device="cpu", assets_path=bundle, progress=False, on_step=on_step)
    torch.save({"step": res.step, "reason": res.stop_reason,
                "state": {k: v.clone() for k, v in res.model.state_dict().items()}},
               os.path.join(out_dir, f"stop{rank}.pt"))


def test_ddp_ranks_agree_a_step_late_on_the_stop_and_on_the_slowest_time(tmp_path, bundle):
    out = _spawn_two(_ddp_stop_worker, tmp_path, bundle)
    r0, r1 = torch.load(out / "stop0.pt"), torch.load(out / "stop1.pt")
    # The request during step 2 is agreed on with step 2's figures, read after step 3 was launched.
    assert (r0["step"], r0["reason"]) == (r1["step"], r1["reason"]) == (3, "signal")
    assert all(torch.equal(r0["state"][k], r1["state"][k]) for k in r0["state"])
    ckpt = load_checkpoint(out / CHECKPOINT_NAME)
    assert ckpt["step"] == 3 and ckpt["train_seconds"] >= 3 * 0.2  # rank 0 counted rank 1's slow steps


def _ddp_nan_worker(rank: int, world: int, port: int, out_dir: str, bundle: str) -> None:
    # The CUDA path (fused Adam, the flag on the device) forced on gloo; rank 1's second batch is NaN.
    _ddp_env(rank, world, port)
    train_mod._fused_adam = lambda device: True
    real, calls, seen = train_mod.synthesize, [], []

    def poisoned(*args, **kwargs):
        batch = real(*args, **kwargs)
        calls.append(1)
        if rank == 1 and len(calls) == 2:
            batch.image = torch.full_like(batch.image, float("nan"))
        return batch

    train_mod.synthesize = poisoned
    torch.optim.Adam.step = _adam_spy(calls, seen)
    cfg = dataclasses.replace(tiny(), out_dir=out_dir, total_steps=3)
    try:
        train(cfg, device="cpu", assets_path=bundle, progress=False)
        error = None
    except NonFiniteLossError as e:
        error = (e.step, e.iteration)
    torch.save({"error": error, "seen": seen}, os.path.join(out_dir, f"nan{rank}.pt"))


def test_ddp_nan_on_one_rank_skips_the_update_on_every_rank(tmp_path, bundle):
    out = _spawn_two(_ddp_nan_worker, tmp_path, bundle)
    n = tiny().train_iter
    for rank in (0, 1):
        r = torch.load(out / f"nan{rank}.pt")
        assert r["error"] == (2, 0), rank  # both ranks stop, at the first bad iteration
        assert r["seen"][:n] == [(1, 0.0, False)] * n, rank
        assert r["seen"][n:] == [(2, 1.0, True)] * n, rank  # rank 0's own losses were finite: skipped too


# --------------------------------------------------------------------------------------------------------------
# configs


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_round_trip_through_json(name, tmp_path):
    cfg = preset(name)
    assert TrainConfig.from_json(cfg.to_json()) == cfg
    cfg.to_json(tmp_path / "c.json")
    assert TrainConfig.from_json(tmp_path / "c.json") == cfg
    assert json.loads(cfg.to_json())["network"]["input_size"] == list(cfg.network.input_size)


def test_tiny_preset_is_the_cpu_smoke_setting():
    cfg = tiny()
    assert cfg.network.width_mult == 0.125 and cfg.network.input_size == (64, 64) and cfg.batch_size == 2


@pytest.mark.parametrize(
    ("field", "value"),
    [("batch_size", 0), ("train_iter", 0), ("lr", -1.0), ("lr_milestones", (0.8, 0.5)), ("grad_clip", 0.0),
     ("observed_mask_input", "both"), ("amp", "fp16"), ("delta_mode", "euler"), ("export_dtype", "int8")],
)
def test_bad_config_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        replace_path(tiny(), field, value)


def test_flow_and_mask_losses_need_the_aux_heads():
    with pytest.raises(ValueError, match="aux_heads"):
        replace_path(tiny(), "network.aux_heads", False)
    cfg = dataclasses.replace(tiny(), loss=dataclasses.replace(tiny().loss, beta=0.0, gamma=0.0),
                              network=dataclasses.replace(tiny().network, aux_heads=False))
    assert not cfg.network.aux_heads


def test_unknown_json_keys_are_refused():
    d = tiny().to_dict()
    d["network"]["depth"] = 3
    with pytest.raises(ValueError, match="depth"):
        TrainConfig.from_dict(d)


def test_lr_schedule_divides_by_ten_at_half_and_three_quarters():
    cfg = dataclasses.replace(tiny(), total_steps=100, lr=1e-4)
    assert [cfg.lr_at(s) for s in (0, 49)] == [1e-4, 1e-4]
    assert cfg.lr_at(50) == pytest.approx(1e-5) and cfg.lr_at(74) == pytest.approx(1e-5)
    assert cfg.lr_at(75) == pytest.approx(1e-6) and cfg.lr_at(99) == pytest.approx(1e-6)
    warm = dataclasses.replace(cfg, warmup_steps=10)
    assert warm.lr_at(0) == pytest.approx(1e-5) and warm.lr_at(9) == pytest.approx(1e-4)


def test_time_budget_sizes_the_run_and_its_schedule(tmp_path, bundle, capsys):
    cfg = dataclasses.replace(tiny(), total_steps=1000, time_budget_minutes=1.0)
    assert cfg.lr_at(0, 29.0) == cfg.lr and cfg.lr_at(0, 30.0) == pytest.approx(cfg.lr * 0.1)
    assert cfg.lr_at(0, 45.0) == pytest.approx(cfg.lr * 0.01) and cfg.lr_at(500, 0.0) == pytest.approx(cfg.lr * 0.1)
    short = _cfg(tmp_path, "run", total_steps=1000, time_budget_minutes=1e-4)  # 6 ms: over after one step
    res = train(short, device="cpu", assets_path=bundle, progress=True)
    assert res.finished and res.step == 1 and res.export_path is not None
    # The bar shows the budget's progress (not step 1 of total_steps' 1,000, with a remaining time to match).
    bar = capsys.readouterr().err.split("\r")[-1]
    assert "train x1 step 1: 100%|" in bar and "/1000" not in bar, bar
    steps = _cfg(tmp_path, "steps", total_steps=1)
    train(steps, device="cpu", assets_path=bundle, progress=True)
    assert "1/1 [" in capsys.readouterr().err.split("\r")[-1]
    with pytest.raises(ValueError, match="time_budget_minutes"):
        replace_path(tiny(), "time_budget_minutes", 0.0)


def test_every_config_field_has_a_docstring():
    missing = [path for path, _, _, doc in flat_fields(TrainConfig) if not doc]
    assert missing == []
    assert "unrolled" in field_docs(TrainConfig)["train_iter"].lower()


def test_h100_preset_exports_under_25_mb(tmp_path):
    cfg = h100_20min()
    assert cfg.network.input_size == (192, 256) and cfg.batch_size == 64 and cfg.time_budget_minutes == 20.0
    path = export_weights(DeepIMNet(cfg.network), cfg, tmp_path / "w.safetensors")
    assert path.stat().st_size < 25e6
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["dtype"] == "bfloat16" and meta["num_parameters"] == 6_319_015  # as the preset's docstring says
    assert path.stat().st_size < 16 * 2**20  # one file the GPU host can send back
    assert not load_model(path).config.aux_heads


def test_export_over_budget_is_an_error(tmp_path):
    cfg = dataclasses.replace(tiny(), max_export_mb=0.1)
    with pytest.raises(ValueError, match="max_export_mb"):
        export_weights(DeepIMNet(cfg.network), cfg, tmp_path / "w.safetensors")


# --------------------------------------------------------------------------------------------------------------
# command line


def test_cli_flags_override_the_preset(capsys):
    assert main(["train", "--preset", "tiny", "--batch-size", "3", "--network.width-mult", "0.25",
                 "--synth.image-size", "64,96", "--grad-clip", "none", "--print-config"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["batch_size"] == 3 and d["network"]["width_mult"] == 0.25 and d["synth"]["image_size"] == [64, 96]
    with pytest.raises(SystemExit, match="deepim-warp train: batch_size"):
        main(["train", "--preset", "tiny", "--batch-size", "x", "--print-config"])


def test_cli_train_in_chunks_then_export(tmp_path, bundle, capsys):
    run = str(tmp_path / "run")
    base = ["train", "--preset", "tiny", "--out-dir", run, "--total-steps", "2", "--assets", bundle,
            "--device", "cpu", "--no-progress"]
    assert main([*base, "--max-steps", "1"]) == 0
    assert "--resume to continue" in capsys.readouterr().out
    assert main([*base, "--resume"]) == 0
    assert (tmp_path / "run" / MODEL_NAME).is_file()
    assert main(["train", "--out-dir", run, "--export-only", "--export-to", str(tmp_path / "w.safetensors")]) == 0
    assert "exported step 2" in capsys.readouterr().out
    assert load_model(tmp_path / "w.safetensors").config.input_size == (64, 64)


def test_config_flags_take_numpy_bools_and_save_them_as_json_bools():
    # NetworkConfig's, TrainConfig's and SynthConfig's own bool checks refused numpy.bool_ (np.True_ from an
    # array of settings), which check_bool and every function's flags take
    import numpy as np
    from deepim_warp.training.synth import SynthConfig

    from deepim_warp.checks import BoolTypeError
    from deepim_warp.network import NetworkConfig

    net = NetworkConfig(use_depth=np.bool_(True), aux_heads=np.bool_(True), center_input=np.bool_(False))
    synth = SynthConfig(random_light=np.bool_(False))
    cfg = TrainConfig(network=net, synth=synth, channels_last=np.bool_(False), conv1_space_to_depth=np.bool_(True))
    flags = (net.use_depth, net.aux_heads, net.center_input, synth.random_light, cfg.channels_last,
             cfg.conv1_space_to_depth)
    assert flags == (True, True, False, False, False, True) and all(type(v) is bool for v in flags)
    back = TrainConfig.from_json(cfg.to_json())  # json.dumps took no np.bool_ ("not JSON serializable")
    assert back == cfg and json.loads(cfg.to_json())["network"]["use_depth"] is True
    assert json.dumps(net.to_dict()) and NetworkConfig.from_dict(net.to_dict()) == net
    for make, name in ((lambda v: NetworkConfig(use_depth=v), "use_depth"),
                       (lambda v: SynthConfig(random_light=v), "random_light"),
                       (lambda v: TrainConfig(channels_last=v), "channels_last")):
        for bad in (1, "no", None):  # the same message and error everywhere (a TypeError and a ValueError)
            with pytest.raises(BoolTypeError, match=rf"^{name}: expected a bool, got {bad!r}$"):
                make(bad)
