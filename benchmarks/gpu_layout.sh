# Sourced by the GPU-host scripts (gpu_suite.sh, gpu_train.sh). Sets `py` (PYTHON, default python3) and, where
# the package is not installed (a GPU host with warp, kornia and trimesh on PYTHONPATH only), lays this checkout
# out as installed (deepim_warp/ with kernels/ and training/ inside) in a temporary folder put first on
# PYTHONPATH; Python then runs with -P so the checkout itself does not shadow it. Needs `repo` set.
#
# `pack`: the device tool brings back at most 8 files of 16 MiB, so with PACK=FILE.tgz set, each script calls
# this after every step to rewrite FILE.tgz with everything in `out` but the weights (*.safetensors), which
# travel as their own file, and `deepim-warp eval`'s overlay grids (overlays_*.png, about 12 MB each at --n 96:
# with them the archive of gpu_train.sh outgrew 16 MiB and did not come back; `deepim-warp eval` with the weights
# that did come back draws the same overlays anywhere). A step cut short or killed still leaves the last
# complete archive (the new one is written beside it and then renamed over it).
py=${PYTHON:-python3}
if ! (cd / && $py -c "import deepim_warp.kernels" 2>/dev/null); then
  layout=$(mktemp -d)
  mkdir -p "$layout/deepim_warp"
  cp -r "$repo/deepim_warp/." "$layout/deepim_warp/"
  cp -r "$repo/kernels" "$layout/deepim_warp/kernels"
  cp -r "$repo/training" "$layout/deepim_warp/training"
  export PYTHONPATH="$layout${PYTHONPATH:+:$PYTHONPATH}"
  py="$py -P"
  echo "package laid out in $layout"
fi
# asset_args: sets the array `a` to `--assets FILE` for ASSETS (default out/assets.npz in the checkout) where that
# file exists, else to nothing (the bundled demo set), saying so. One rule for every script's training and eval.
asset_args() {
  local f=${ASSETS:-$repo/out/assets.npz}
  if [[ -f $f ]]; then a=(--assets "$f"); else echo "no $f: the bundled demo assets"; a=(); fi
}
pack() {
  [[ -n ${PACK:-} ]] || return 0
  mkdir -p "$(dirname "$PACK")" && tar -czf "$PACK.part" --exclude='*.safetensors' --exclude='overlays_*.png' -C "$out" . && mv -f "$PACK.part" "$PACK"
}
