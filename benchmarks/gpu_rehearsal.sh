#!/usr/bin/env bash
# Rehearse the offline GPU check here, on the CPU, without a package registry:
#
#   bash benchmarks/gpu_rehearsal.sh      # as root (unshare -n); about 4 minutes with the venv made
#
# 1. a fresh virtual environment ($REHEARSAL_DIR/venv) holding only what the GPU machine has
#    (torch CPU, numpy, h5py, typer, rich, tensorboard, onnx, onnxruntime, pytest, scipy,
#    matplotlib, imageio, pyyaml), installed while the network is still there (kept for the next
#    rehearsal);
# 2. the bundle built for this Python (benchmarks/gpu_bundle.py --python 3.11, with the project's
#    .venv, which has the retargeter for the sample library);
# 3. with the network cut (unshare -n), as on the GPU machine: pip is shown to reach nothing; the
#    run folders but the last are received one by one into an empty store, an install with pieces
#    still missing is refused by name, then benchmarks/gpu_check.sh runs with only the last run
#    folder, on the CPU at tiny sizes.
set -eu
cd "$(dirname "$0")/.."
REH=${REHEARSAL_DIR:-/tmp/stubborn_rehearsal}
BUILD_PY=${BUILD_PYTHON:-.venv/bin/python}
PYV=$(python3 -c 'import sys; print(f"{sys.version_info.major}.{sys.version_info.minor}")')
TAG=cp${PYV/./}
BASE="numpy h5py typer rich tensorboard onnx onnxruntime pytest scipy matplotlib imageio pyyaml"
t0=$(date +%s)
stamp() { echo "--- $1 ($(( $(date +%s) - t0 )) s)"; }

stamp "1. the GPU machine's packages in $REH/venv"
if [ ! -f "$REH/venv/.baseline" ]; then
    rm -rf "$REH/venv" && python3 -m venv "$REH/venv"
    "$REH/venv/bin/pip" install -q torch==2.13.0 2>&1 | grep -v "WARNING: Location" || true
    "$REH/venv/bin/pip" install -q $BASE 2>&1 | grep -v "WARNING: Location" || true
    touch "$REH/venv/.baseline"
fi
"$REH/venv/bin/python" -c "
import importlib.util as u
gone = [m for m in ('mujoco', 'mujoco_warp', 'warp', 'rsl_rl', 'tensordict', 'mink', 'pinocchio', 'placo', 'git') if u.find_spec(m)]
assert not gone, f'the rehearsal venv must not have {gone}'
import torch; print('baseline venv: torch', torch.__version__, '- no mujoco, warp, rsl_rl, tensordict, mink, pin, placo')"

stamp "2. the bundle for Python $PYV"
(cd benchmarks && OMP_NUM_THREADS=1 "../$BUILD_PY" gpu_bundle.py --python "$PYV" 2>&1 | grep -v "WARNING: Location")
BUNDLE=gpu_bundle/$TAG
LAST=$(ls -d "$BUNDLE"/run* | sort -V | tail -1)
mkdir -p "$REH/lastrun" && rm -f "$REH/lastrun"/run* && ln -s "$PWD/$LAST" "$REH/lastrun/$(basename "$LAST")"

stamp "3. network off (unshare -n): receive, refuse an incomplete install, then the check"
REH=$REH BUNDLE=$BUNDLE LAST=$LAST unshare -n bash -c '
    set -u
    PY=$REH/venv/bin/python STORE=$REH/store
    if timeout 30 $PY -m pip download -q --no-deps --no-cache-dir -d "$REH/dl" mujoco==4.0.1 >/dev/null 2>&1; then
        echo "the network is still there: not a rehearsal"; exit 1
    fi
    echo "network off: pip download mujoco failed, as on the GPU machine"
    rm -rf "$STORE" "$REH/out"
    for run in $(ls -d "$BUNDLE"/run* | sort -V); do
        [ "$run" = "$LAST" ] && break
        $PY benchmarks/gpu_install.py receive "$run" --store "$STORE" || exit 1
    done
    if $PY benchmarks/gpu_install.py install --store "$STORE"; then
        echo "an install with pieces missing went through"; exit 1
    fi
    echo "(refused, exit code 2, as it should)"
    OMP_NUM_THREADS=1 PYTHON=$PY STUBBORN_GPU_STORE=$STORE BUNDLE=$REH/lastrun OUT=$REH/out \
        DEVICE=cpu SIZES=4 TRAIN_ENVS=4 TRAIN_MIN=0.3 bash benchmarks/gpu_check.sh
'
stamp "rehearsal done; log: $REH/out/gpu_check.log"
