#!/bin/bash
# One resumable training chunk on a GPU host, then the exported weights evaluated next to the bundled ones.
#
# Usage: bash benchmarks/gpu_train.sh OUT_DIR MINUTES [RUN_DIR] [-- extra `deepim-warp train` arguments]
#   MINUTES    wall-clock budget of the training command (it checkpoints and exits before it runs out);
#   RUN_DIR    the run folder (default runs/h100; kept between calls while the host stays warm): continued
#              with --resume where it holds a checkpoint, or a portable snapshot (snapshot.safetensors and
#              snapshot_aux.safetensors: a warm restart with a fresh optimiser, e.g. on a new host from the
#              two files an earlier call brought back), else started from the h100_20min preset plus the
#              extra arguments (e.g. --time-budget-minutes 8 to fit the learning-rate schedule to one call).
# ASSETS (default out/assets.npz, else the bundled demo set) is the asset bundle; EVAL_N (default 96) the scenes
# per split of `deepim-warp eval`, 0 for none (a chunk that is not the last: train and export only). OUT_DIR
# receives the log, the curves, config.json, the exported weights (model.safetensors + model.json) and
# eval_run/ and eval_bundled/ (eval.json and the overlays). PACK=FILE.tgz keeps an archive of OUT_DIR, without
# the weights and the overlay PNGs, up to date after every step, and copies the weights and the run's snapshot
# beside it (see gpu_layout.sh), so that a run the host takes with it can go on elsewhere.
# Exits, after the last pack, with the training command's exit status where it failed, else the export's, else
# the first failed evaluation's (0: all succeeded); each log (train.txt, export.txt, eval_*.txt) ends with rc=N.
set -u
out=${1:?usage: gpu_train.sh OUT_DIR MINUTES [RUN_DIR] [-- train arguments]}
minutes=${2:?usage: gpu_train.sh OUT_DIR MINUTES [RUN_DIR] [-- train arguments]}
shift 2
run=runs/h100
if (( $# )) && [[ $1 != -- ]]; then run=$1; shift; fi
[[ ${1:-} == -- ]] && shift
n=${EVAL_N:-96}
[[ $n =~ ^[0-9]+$ ]] || { echo "gpu_train.sh: EVAL_N: expected a whole number of scenes (0: no eval), got '$n'" >&2; exit 2; }
here=$(cd "$(dirname "$0")" && pwd)
repo=$(dirname "$here")
mkdir -p "$out"
. "$here/gpu_layout.sh"
cd "$repo"
asset_args
cli="$py -m deepim_warp.cli"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$out/gpu.txt"
if [[ -f $run/checkpoint.pt || ( -f $run/snapshot.safetensors && -f $run/snapshot_aux.safetensors ) ]]; then
  $cli train --out-dir "$run" --resume --max-minutes "$minutes" "${a[@]}" --no-progress 2>&1 | tee "$out/train.txt"
else
  $cli train --out-dir "$run" --max-minutes "$minutes" "${a[@]}" --no-progress "$@" 2>&1 | tee "$out/train.txt"
fi
rc=${PIPESTATUS[0]}
echo "rc=$rc" >> "$out/train.txt"
cp "$run"/log.csv "$run"/curves.png "$run"/config.json "$out"/ 2>/dev/null
pack
# keep RC: the exit status of the first failed step (training first), 0 while all succeeded.
keep() { (( rc == 0 )) && rc=$1; return 0; }
rm -f "$out/model.safetensors"  # an older chunk's weights must not pass for this one's if the export fails
$cli train --out-dir "$run" --export-only --export-to "$out/model.safetensors" > "$out/export.txt" 2>&1
s=$?; echo "rc=$s" >> "$out/export.txt"; keep "$s"
if [[ -n ${PACK:-} ]]; then
  for f in "$out/model.safetensors" "$run/snapshot.safetensors" "$run/snapshot_aux.safetensors"; do
    [[ -f $f ]] && cp "$f" "$(dirname "$PACK")/"
  done
fi
pack
if (( n > 0 )) && [[ -f $out/model.safetensors ]]; then
  $cli eval --weights "$out/model.safetensors" "${a[@]}" --train-config "$run/config.json" --n "$n" \
    --out-dir "$out/eval_run" --no-progress > "$out/eval_run.txt" 2>&1
  s=$?; echo "rc=$s" >> "$out/eval_run.txt"; keep "$s"
  pack
  $cli eval "${a[@]}" --train-config "$run/config.json" --n "$n" --out-dir "$out/eval_bundled" --no-progress \
    > "$out/eval_bundled.txt" 2>&1
  s=$?; echo "rc=$s" >> "$out/eval_bundled.txt"; keep "$s"
  pack
  tail -n 30 "$out/eval_run.txt" "$out/eval_bundled.txt"
fi
exit "$rc"
