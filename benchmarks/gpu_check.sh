#!/usr/bin/env bash
# One-shot GPU check of the MuJoCo Warp backend, under 8 minutes in total; each part is time-boxed
# and a failing part does not stop the next ones. Run from the repository root on a CUDA machine:
#
#   bash benchmarks/gpu_check.sh            # PYTHON=... to use another interpreter
#
# 1. install this checkout and the [gpu] extra (skipped when they import)       <= 30 + 30 s
# 2. parity test against MuJoCo C on CUDA (tests/trainer/physics/test_backend_warp.py); on a cold Warp cache
#    this is where the CUDA kernels compile (cached for the next parts)          <= 110 s
# 3. physics / env.step / end-to-end PPO throughput at 1024, 4096, 8192 envs    <= 95 s
# 4. 3 minutes of training at 4096 envs, paper defaults (PT from the first iteration, AdpS,
#    domain randomization, pushes) on the bundled sample (retargeted first, <= 20 s); learning
#    figures at start and end                                                     <= 215 s
# (the issue asked for 4 minutes of training; 3 is what fits the 8 minutes with the rest)
# mjlab's G1 tracking task is not timed here: mjlab pins another mujoco/mujoco-warp and needs its own
# virtual environment, whose install alone would not fit this budget.
# Sizes can be changed to try the script on a CPU: DEVICE=cpu SIZES="4" TRAIN_ENVS=4 TRAIN_MIN=0.3
set -u
cd "$(dirname "$0")/.."
PY=${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}
case "$PY" in */*) PY="$(cd "$(dirname "$PY")" && pwd)/$(basename "$PY")" ;; *) PY=$(command -v "$PY") ;; esac
OUT=${OUT:-$(mktemp -d)}
DEVICE=${DEVICE:-cuda}
SIZES=${SIZES:-1024 4096 8192}
TRAIN_ENVS=${TRAIN_ENVS:-4096}
TRAIN_MIN=${TRAIN_MIN:-3}
WARP_DEVICE=$([ "$DEVICE" = cuda ] && echo cuda:0 || echo "$DEVICE")
start=$(date +%s)
part() { echo; echo "=== $1 ($(( $(date +%s) - start )) s elapsed)"; }

part "GPU"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || echo "nvidia-smi failed"
$PY -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())"

part "1. install the gpu extra"
if ! $PY -c "import stubborn" 2>/dev/null; then  # this checkout, without touching its dependencies
    timeout 30 $PY -m pip install --quiet --no-deps --no-build-isolation -e . || echo "installing stubborn failed"
fi
if ! $PY -c "import mujoco_warp" 2>/dev/null; then
    timeout 30 $PY -m pip install --quiet -e ".[gpu]" || echo "install failed or timed out"
fi
$PY -c "import mujoco_warp, warp; print('mujoco_warp', mujoco_warp.__version__ if hasattr(mujoco_warp, '__version__') else '?', 'warp', warp.__version__)" \
    || { echo "MuJoCo Warp is not importable: nothing else can run"; exit 1; }

part "2. parity test on $WARP_DEVICE (compiles the kernels into the Warp cache)"
STUBBORN_WARP_DEVICE=$WARP_DEVICE timeout 110 $PY -m pytest -q -x -p no:cacheprovider tests/trainer/physics/test_backend_warp.py \
    -k "not cli_trains" -s 2>&1 | grep -v "^Module " | tail -15 || true

part "3. throughput on $DEVICE"
(cd benchmarks && timeout 95 $PY backend_speed.py --backend warp --device "$DEVICE" --num-envs $SIZES \
    --steps 40 --iterations 2 2>&1 | grep -v "^Module \|^\s*(\|^Actor\|^Critic\|MLP\|ELU\|Linear\|Normaliz\|Distribution\|^-\+$\|observation sets\|actor :\|critic :\|^\s*)$" ) || true

part "4. training $TRAIN_MIN min at $TRAIN_ENVS envs, paper defaults, bundled sample"
[ -f "$OUT/sample.h5" ] || timeout 20 "$PY" -c "from stubborn.cli.main import app; app()" retarget \
    -o "$OUT/sample.h5" --overwrite >/dev/null 2>&1 || echo "retargeting the sample failed"
(cd benchmarks && timeout 215 $PY train_learning.py --motions "$OUT/sample.h5" --run-dir "$OUT/run" \
    --minutes "$TRAIN_MIN" --num-envs "$TRAIN_ENVS" --set env.backend=warp --set "runner.device=$DEVICE" \
    --set runner.save_interval=100000 \
    2>&1 | grep -E "^it [0-9]+/|first .* iterations|time budget|wrote|Error|error" | \
    awk 'NR <= 3 || /first|budget|wrote|rror/ {print; next} {last = $0} END {print last}') || true

part "done: $(( $(date +%s) - start )) s in total"
