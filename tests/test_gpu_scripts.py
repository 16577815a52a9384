"""The GPU-host scripts of benchmarks/: step selection and the result archive (run here on CPU, where every CUDA
step fails fast, which is all these tests need)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks"
SCRIPTS = ["gpu_layout.sh", "gpu_suite.sh", "gpu_train.sh"]

pytestmark = pytest.mark.skipif(shutil.which("bash") is None or shutil.which("tar") is None, reason="needs bash, tar")


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ, PYTHON=sys.executable)
    env.update(extra)
    return env


@pytest.mark.parametrize("name", SCRIPTS)
def test_scripts_parse(name):
    subprocess.run(["bash", "-n", str(BENCH / name)], check=True)


def test_suite_rejects_an_unknown_step(tmp_path):
    r = subprocess.run(
        ["bash", str(BENCH / "gpu_suite.sh"), str(tmp_path / "out"), "30"],
        env=_env(STEPS="render tset"),
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2
    assert "STEPS" in r.stderr and "'tset'" in r.stderr and "throughput" in r.stderr


def test_pack_archives_everything_but_the_weights_and_overlays(tmp_path):
    out = tmp_path / "out"
    (out / "sub").mkdir(parents=True)
    (out / "a.txt").write_text("one")
    (out / "sub" / "b.json").write_text("{}")
    (out / "model.safetensors").write_bytes(b"\0" * 64)
    (out / "sub" / "overlays_seen.png").write_bytes(b"\0" * 64)  # eval's grids: too large to come back
    (out / "curves.png").write_bytes(b"\0" * 64)  # other pictures stay
    pack = tmp_path / "ret" / "res.tgz"  # its folder is made by pack
    script = f'repo={REPO}; out={out}; . {BENCH / "gpu_layout.sh"}; pack; echo two > "$out/a.txt"; pack'
    subprocess.run(["bash", "-c", script], env=_env(PACK=str(pack)), check=True, capture_output=True)
    with tarfile.open(pack) as tar:
        names = {n.lstrip("./") for n in tar.getnames()} - {""}
        assert names == {"a.txt", "curves.png", "sub", "sub/b.json"}
        assert tar.extractfile("./a.txt").read() == b"two\n"  # the second pack replaced the first
    assert sorted(p.name for p in pack.parent.iterdir()) == ["res.tgz"]  # no partial archive left


def test_pack_is_off_without_PACK(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.txt").write_text("one")
    env = _env()
    env.pop("PACK", None)
    script = f"repo={REPO}; out={out}; . {BENCH / 'gpu_layout.sh'}; pack"
    subprocess.run(["bash", "-c", script], env=env, check=True, cwd=tmp_path)
    assert sorted(p.name for p in out.iterdir()) == ["a.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no archive written anywhere else either


@pytest.mark.parametrize("step, label, log", [("render", "render table", "render_cuda.txt"),
                                              ("queue", "large-triangle queue table", "raster_queue_cuda.txt")])
def test_suite_runs_only_the_chosen_steps_and_packs(tmp_path, step, label, log):
    out, pack = tmp_path / "out", tmp_path / "suite.tgz"
    subprocess.run(
        ["bash", str(BENCH / "gpu_suite.sh"), str(out), "40"],
        env=_env(STEPS=step, PACK=str(pack)),
        check=True,
        capture_output=True,
        timeout=120,
    )
    timeline = (out / "timeline.txt").read_text().splitlines()
    assert [line.split("] ", 1)[1] for line in timeline] == [label, "done"]
    assert not (out / "tests_cuda.txt").exists() and not (out / "refine_cuda.txt").exists()
    with tarfile.open(pack) as tar:
        names = {n.lstrip("./") for n in tar.getnames()}
    assert {"timeline.txt", log, "gpu.txt"} <= names


def test_train_rejects_a_bad_EVAL_N_before_training(tmp_path):
    r = subprocess.run(
        ["bash", str(BENCH / "gpu_train.sh"), str(tmp_path / "out"), "1", str(tmp_path / "run")],
        env=_env(EVAL_N="some"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert "EVAL_N" in r.stderr and "'some'" in r.stderr
    assert not (tmp_path / "out").exists() and not (tmp_path / "run").exists()  # nothing started


def test_raster_queue_benchmark_agrees_across_settings_on_cpu(tmp_path):
    # Every queue setting must give the same z-buffer as the default (the script raises otherwise); one scene.
    out = tmp_path / "rq.json"
    r = subprocess.run([sys.executable, str(BENCH / "raster_queue.py"), "--device", "cpu", "--batch", "1",
                        "--repeat", "1", "--json", str(out)], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert doc["complete"] and {row["setting"] for row in doc["rows"]} >= {"default", "capped"}
    assert all(row["queued_per_view"] > 0 for row in doc["rows"])
