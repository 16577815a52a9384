"""The GPU-host scripts of benchmarks/ and what they rely on in the benchmarks: step selection, exit status, the
result archive, rows that survive a failure or a signal (run here on CPU, where every CUDA step fails fast, or
with a stand-in for Python, which is all these tests need; the benchmarks themselves at tiny sizes)."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import threading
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
    r = subprocess.run(
        ["bash", str(BENCH / "gpu_suite.sh"), str(out), "40"],
        env=_env(STEPS=step, PACK=str(pack)),
        capture_output=True,
        timeout=120,
    )
    timeline = (out / "timeline.txt").read_text().splitlines()
    assert [line.split("] ", 1)[1] for line in timeline] == [label, "done"]
    assert not (out / "tests_cuda.txt").exists() and not (out / "refine_cuda.txt").exists()
    with tarfile.open(pack) as tar:
        names = {n.lstrip("./") for n in tar.getnames()}
    assert {"timeline.txt", log, "gpu.txt"} <= names
    # The step ran as far as its device (here, without CUDA, it fails there): its options were accepted.
    text = (out / log).read_text()
    assert "usage:" not in text and "unrecognized arguments" not in text and "error: argument" not in text, text
    assert r.returncode == _rc(text)  # the suite exits with its (one) step's status


def _rc(log: str) -> int:
    """The exit status a GPU-host script logged as the last line of a step's log (``rc=N``)."""
    last = log.rstrip("\n").rsplit("\n", 1)[-1]
    assert last.startswith("rc="), log[-500:]
    return int(last[3:])


def _fake_python(path: Path, body: str) -> str:
    """An executable bash script at ``path`` standing in for Python (PYTHON=...): ``-c`` checks succeed."""
    path.write_text("#!/bin/bash\n[[ ${1:-} == -c ]] && exit 0  # the import checks\n" + body)
    path.chmod(0o755)
    return str(path)


def test_suite_exits_with_its_worst_step_and_kills_a_step_deaf_to_SIGTERM(tmp_path):
    # conv1 fails, pointwise ignores timeout's SIGTERM (killed 10 s later: rc 137), refine succeeds; the suite
    # goes on after each, packs at the end and exits with the highest status.
    py = _fake_python(tmp_path / "python", """case $(basename -- "$1") in
  conv1.py) echo "conv1 fails"; exit 3 ;;
  pointwise.py) trap '' TERM; exec sleep 60 ;;
  *) exit 0 ;;
esac
""")
    out, pack = tmp_path / "out", tmp_path / "suite.tgz"
    r = subprocess.run(
        ["bash", str(BENCH / "gpu_suite.sh"), str(out), "7"],
        env=_env(PYTHON=py, STEPS="conv1 pointwise refine", PACK=str(pack)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 137, r.stdout + r.stderr
    timeline = [line.split("] ", 1)[1] for line in (out / "timeline.txt").read_text().splitlines()]
    assert timeline == ["conv1 table", "pointwise tables", "refine tables", "done"]
    logs = {name: _rc((out / name).read_text()) for name in ("conv1_cuda.txt", "pointwise_cuda.txt", "refine_cuda.txt")}
    assert logs == {"conv1_cuda.txt": 3, "pointwise_cuda.txt": 137, "refine_cuda.txt": 0}
    with tarfile.open(pack) as tar:  # the final pack came after the last step
        assert "./refine_cuda.txt" in tar.getnames() and "./timeline.txt" in tar.getnames()
        assert tar.extractfile("./timeline.txt").read().decode().rstrip().endswith("done")


# The `deepim-warp train` / `eval` stand-in for gpu_train.sh: exits with FAKE_TRAIN_RC, FAKE_EXPORT_RC
# (writing --export-to on success) or FAKE_EVAL_RC.
_FAKE_CLI = """args=" $* "
if [[ $args == *" --export-only "* ]]; then
  if (( ${FAKE_EXPORT_RC:-0} == 0 )); then
    prev=; for x in "$@"; do [[ $prev == --export-to ]] && echo weights > "$x"; prev=$x; done
  fi
  exit "${FAKE_EXPORT_RC:-0}"
fi
[[ $args == *" eval "* ]] && exit "${FAKE_EVAL_RC:-0}"
exit "${FAKE_TRAIN_RC:-0}"
"""


@pytest.mark.parametrize("train, export, evaluate, expected", [(0, 0, 0, 0), (3, 0, 0, 3), (0, 1, 0, 1), (3, 1, 0, 3),
                                                                (0, 0, 4, 4)])
def test_train_exits_with_the_first_failed_step(tmp_path, train, export, evaluate, expected):
    py = _fake_python(tmp_path / "python", _FAKE_CLI)
    out, pack = tmp_path / "out", tmp_path / "ret" / "train.tgz"
    r = subprocess.run(
        ["bash", str(BENCH / "gpu_train.sh"), str(out), "1", str(tmp_path / "run")],
        env=_env(PYTHON=py, EVAL_N="1", PACK=str(pack), FAKE_TRAIN_RC=str(train), FAKE_EXPORT_RC=str(export),
                 FAKE_EVAL_RC=str(evaluate)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == expected, r.stdout + r.stderr
    assert _rc((out / "train.txt").read_text()) == train and _rc((out / "export.txt").read_text()) == export
    if export == 0:  # evaluated with the exported weights
        assert _rc((out / "eval_run.txt").read_text()) == evaluate
    else:
        assert not (out / "eval_run.txt").exists()
    with tarfile.open(pack) as tar:  # packed after the last step, whatever failed
        assert "./export.txt" in tar.getnames()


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
    assert doc["complete"] and {row["setting"] for row in doc["rows"]} >= {"default", "capped", "fine off"}
    assert {row["workload"] for row in doc["rows"]} == {"visibility", "crop"}
    assert all(row["queued_per_view"] > 0 for row in doc["rows"])
    crop = [row for row in doc["rows"] if row["workload"] == "crop"]
    assert all(row["size"] == [480, 640] and row["views"] == 1 for row in crop)


def test_train_throughput_raster_settings_parse_and_restore():
    spec = importlib.util.spec_from_file_location("train_throughput", BENCH / "train_throughput.py")
    tt = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tt)
    render_mod = importlib.import_module("deepim_warp.render")
    assert tt.raster_arg("groups=16384,fine=off") == {"groups": 16384, "fine": False}
    assert tt.raster_arg("large=0") == {"large": 0}
    for bad, words in (("bogus=1", "bogus"), ("groups=0", "whole number"), ("fine=yes", "on or off"),
                       ("groups=1e4", "whole number")):
        with pytest.raises(argparse.ArgumentTypeError, match=words):
            tt.raster_arg(bad)
    before = tt._raster_defaults()
    with tt.raster_setting({"groups": 123, "fine": not before["fine"], "large": 7}):
        assert tt._raster_defaults() == {"groups": 123, "fine": not before["fine"], "large": 7}
        assert render_mod.LARGE_GROUPS == 123
    assert tt._raster_defaults() == before


def test_train_throughput_cut_by_a_signal_keeps_its_rows_flagged(tmp_path):
    # Two rows (64x64 direct, then with conv1 as space-to-depth); SIGTERM once the second row's training logs
    # its first interval: the first row stays, the second is kept flagged, no kernel profile, non-zero exit.
    out, prof = tmp_path / "tt.json", tmp_path / "kernels.txt"
    cmd = [sys.executable, str(BENCH / "train_throughput.py"), "--device", "cpu", "--preset", "tiny",
           "--input-sizes", "64x64", "--conv1-s2d", "--steps", "20", "--log-interval", "2", "--json", str(out),
           "--kernel-profile", str(prof)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path,
                         env=_env(PYTHONUNBUFFERED="1"))
    watchdog = threading.Timer(120, p.kill)
    watchdog.start()
    lines, firsts = [], 0
    try:
        for line in p.stdout:
            lines.append(line)
            if line.startswith("step 2/"):  # a row's first log interval: inside train(), its handler installed
                firsts += 1
                if firsts == 2:
                    p.send_signal(signal.SIGTERM)
        rc = p.wait()
    finally:
        watchdog.cancel()
    text = "".join(lines)
    assert firsts == 2 and rc == 1, text[-3000:]
    assert "stopped (signal)" in text
    doc = json.loads(out.read_text())
    assert doc["complete"] is False and len(doc["rows"]) == 2
    first, cut = doc["rows"]
    assert "stopped" not in first and first["measured"] and first["intervals"] == 9
    assert cut["conv1_space_to_depth"] and cut["stopped"] == "signal" and 2 <= cut["steps_done"] < 20
    assert cut["measured"] == (cut["intervals"] > 0) and (cut["samples_per_s"] is None) == (not cut["measured"])
    assert not prof.exists()


def _load_refine_benchmark():
    spec = importlib.util.spec_from_file_location("refine_benchmark", BENCH / "refine.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_TINY_REFINE = ["--device", "cpu", "--width-mult", "0.125", "--input-size", "32x32", "--image-size", "48x64",
                "--subdivisions", "1", "--repeats", "1", "--warmup", "0"]


def test_refine_benchmark_times_the_graph_capture_before_the_kernel_profile(tmp_path, monkeypatch):
    bench = _load_refine_benchmark()
    order = []

    def recorded(name):
        real = getattr(bench, name)

        def call(*args, **kwargs):
            order.append(name)
            return real(*args, **kwargs)

        return call

    for name in ("_time_graph", "_write_kernel_profile"):
        monkeypatch.setattr(bench, name, recorded(name))
    out = tmp_path / "refine.json"
    bench.main([*_TINY_REFINE, "--batch", "1", "--cuda-graph", "--kernel-profile", str(tmp_path / "k.txt"),
                "--json", str(out)])
    # The graph timing's first call must be the first cuda_graph=True call (on CUDA, the capture).
    assert order == ["_time_graph", "_write_kernel_profile"]
    doc = json.loads(out.read_text())
    assert doc["complete"] is True and [r["batch"] for r in doc["rows"]] == [1]
    assert "first_call_s" in doc["rows"][0]["graph"]
    assert "cuda_graph=True replay" in (tmp_path / "k.txt").read_text()


def test_refine_benchmark_keeps_its_rows_when_a_later_one_fails(tmp_path, monkeypatch):
    bench = _load_refine_benchmark()
    real = bench.refine

    def refine(image, K, mesh, T0, **kw):
        if T0.shape[0] == 2:
            raise RuntimeError("the second row fails")
        return real(image, K, mesh, T0, **kw)

    monkeypatch.setattr(bench, "refine", refine)
    out = tmp_path / "refine.json"
    with pytest.raises(RuntimeError, match="second row"):
        bench.main([*_TINY_REFINE, "--batch", "1,2", "--json", str(out)])
    doc = json.loads(out.read_text())
    assert doc["complete"] is False and [r["batch"] for r in doc["rows"]] == [1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["refine.json"]  # no temporary file left
