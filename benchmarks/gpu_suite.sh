#!/bin/bash
# The GPU figures of benchmarks/RESULTS.md in one command, most needed first, within a time budget:
#   1. the CUDA tests of the renderer, refine, the network and its fused kernels (pytest; CPU cases skip where
#      warp has no CPU);
#   2. benchmarks/conv1.py --device cuda (conv1 direct and as a space-to-depth convolution, on its own) and
#      benchmarks/pointwise.py --device cuda (bias + LeakyReLU and the auxiliary heads' upsampling, alone);
#   3. benchmarks/render.py --device cuda (the rendering table; JSON rewritten after every row);
#   4. benchmarks/refine.py --device cuda --cuda-graph --conv1-s2d --kernel-profile (the refinement tables);
#   5. benchmarks/raster_queue.py --device cuda (the large-triangle queue's settings on the training scenes'
#      visibility pass, for the demo set and ASSETS);
#   6. benchmarks/train_throughput.py --device cuda (the training throughput and phase shares, at the
#      target's 480x640 network input and at the h100_20min preset's 192x256, then at 480x640 with conv1 as a
#      space-to-depth convolution, then at 480x640 once per RASTER setting (default none: space-separated
#      train_throughput.py --raster settings such as "groups=16384 fine=off"); and a kernel profile of three
#      steps at 480x640, per phase).
# Each step gets what is left of the budget (a step cut short keeps what it wrote; the tests at most a quarter
# of it, so a short call still reaches the tables); outputs go to OUT_DIR. At the end of its share a step gets
# SIGTERM, and SIGKILL 10 s later if it is still running (train_throughput.py stops at the end of a training
# step, which can take that long), so the suite may run up to 10 s past its budget. The suite exits with the
# highest exit status of its steps (0 when all succeeded; 124: a step ran out of time, 137: it was then killed),
# after its final pack, and each step's log ends with its own (rc=N).
#
# Usage: bash benchmarks/gpu_suite.sh OUT_DIR [SECONDS] (default 540). STEPS (default "tests conv1 pointwise
# render refine queue throughput") picks the steps, so a host that may be taken back mid-call can run them as several short
# calls; PACK=FILE.tgz keeps an archive of OUT_DIR up to date after every step (see gpu_layout.sh).
# Where the package is not installed (a GPU host with warp, kornia and trimesh on PYTHONPATH only), this
# checkout is laid out as installed (deepim_warp/ with kernels/ and training/ inside) in a temporary folder
# put first on PYTHONPATH, and Python runs with -P so the checkout itself does not shadow it. PYTHON (default
# python3) runs everything; ASSETS (default out/assets.npz, the bundle gpu_train.sh trains on, else the bundled
# demo set) is the asset bundle the throughput rows synthesise their scenes from.
set -u
out=${1:?usage: gpu_suite.sh OUT_DIR [SECONDS]}
budget=${2:-540}
here=$(cd "$(dirname "$0")" && pwd)
repo=$(dirname "$here")
mkdir -p "$out"
t0=$(date +%s)
. "$here/gpu_layout.sh"
asset_args
left() { echo $(( budget - ($(date +%s) - t0) )); }
# cap WANT: seconds for the next step, at most WANT and what is left (earlier steps come first).
cap() { local c=$1 l=$(( $(left) - 5 )); (( l < c )) && c=$l; (( c < 1 )) && c=1; echo "$c"; }
step() { pack; echo "[$(( $(date +%s) - t0 ))s] $*" | tee -a "$out/timeline.txt"; }
all_steps="tests conv1 pointwise render refine queue throughput"  # every step below, in their order
steps=" ${STEPS:-$all_steps} "
for s in $steps; do
  if [[ " $all_steps " != *" $s "* ]]; then
    echo "gpu_suite.sh: STEPS: unknown step '$s' (expected some of: $all_steps)" >&2; exit 2
  fi
done
want() { [[ $steps == *" $1 "* ]]; }

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$out/gpu.txt" 2>&1
$py -c "import torch, warp, kornia; print('torch', torch.__version__, '| warp', warp.__version__, '| kornia', \
kornia.__version__)" >> "$out/gpu.txt" 2>&1
cat "$out/gpu.txt"

# run NAME LABEL SECONDS LOG TAIL CMD...: where STEPS has NAME, CMD under `timeout` (at most SECONDS of what is
# left, then SIGTERM, then SIGKILL 10 s later), its output and exit status in OUT_DIR/LOG, the last TAIL lines of
# it echoed; the highest exit status so far in `worst`.
worst=0
run() {
  local name=$1 label=$2 secs=$3 log=$out/$4 n=$5 rc
  shift 5
  want "$name" || return 0
  step "$label"
  timeout -k 10 "$(cap "$secs")" "$@" > "$log" 2>&1
  rc=$?
  echo "rc=$rc" >> "$log"; tail -n "$n" "$log"
  if (( rc > worst )); then worst=$rc; fi
  return 0
}

run tests "tests (CUDA cases)" $(( budget / 4 < 120 ? budget / 4 : 120 )) tests_cuda.txt 6 \
  env -C "$repo" $py -m pytest -q -p no:cacheprovider tests/test_render.py tests/test_refine.py \
  tests/test_network.py tests/test_fused.py tests/test_flow.py tests/test_synth.py tests/test_train.py tests/test_transfer.py \
  -k "cuda or coverage or outputs or raycast or graph or channels"
run conv1 "conv1 table" 60 conv1_cuda.txt 20 \
  $py "$here/conv1.py" --device cuda --batch 64 16 --json "$out/conv1_cuda.json"
run pointwise "pointwise tables" 60 pointwise_cuda.txt 20 \
  $py "$here/pointwise.py" --device cuda --batch 64 16 --json "$out/pointwise_cuda.json"
run render "render table" 90 render_cuda.txt 40 \
  $py "$here/render.py" --device cuda --json "$out/render_cuda.json"
run refine "refine tables" 120 refine_cuda.txt 30 \
  $py "$here/refine.py" --device cuda --repeats 10 --batch 1,16,64 --cuda-graph --conv1-s2d \
  --kernel-profile "$out/refine_kernels.txt" --json "$out/refine_cuda.json"
run queue "large-triangle queue table" 60 raster_queue_cuda.txt 40 \
  $py "$here/raster_queue.py" --device cuda --assets demo "${a[@]:1}" --json "$out/raster_queue_cuda.json"
run throughput "training throughput" 300 train_throughput.txt 15 \
  $py "$here/train_throughput.py" --device cuda --steps 20 --input-sizes 480x640 192x256 \
  "${a[@]}" --json "$out/train_throughput.json" --kernel-profile "$out/train_kernels.txt" \
  --conv1-s2d ${RASTER:+--raster $RASTER}
step "done"
pack
exit "$worst"
