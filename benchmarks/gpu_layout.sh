# Sourced by the GPU-host scripts (gpu_suite.sh, gpu_train.sh). Sets `py` (PYTHON, default python3) and, where
# the package is not installed (a GPU host with warp, kornia and trimesh on PYTHONPATH only), lays this checkout
# out as installed (deepim_warp/ with kernels/ and training/ inside) in a temporary folder put first on
# PYTHONPATH; Python then runs with -P so the checkout itself does not shadow it. Needs `repo` set.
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
