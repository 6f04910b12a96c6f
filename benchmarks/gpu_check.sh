#!/usr/bin/env bash
# One-shot GPU check of the MuJoCo Warp backend on a machine that reaches no package registry, under
# 6.5 minutes; each part is time-boxed and a failing part does not stop the next ones. Everything it
# prints also goes to $OUT/gpu_check.log (with $OUT/nvidia_smi.csv, GPU memory every second, and
# $OUT/learning_curve.png). Run from the repository root:
#
#   bash benchmarks/gpu_check.sh     # PYTHON=... another interpreter; README "Training on GPUs" says how
#                                    # to send the bundle (benchmarks/gpu_bundle.py) over several runs
#
# 1. install the bundle from the run folders carried in this run and the pieces earlier runs left in
#    the store (benchmarks/gpu_install.py; reports what is missing or wrong by name and stops)  <= 120 s
# 2. parity test against MuJoCo C on CUDA (tests/trainer/physics/test_backend_warp.py); on a cold Warp cache
#    this is where the CUDA kernels compile (cached for the next parts)                          <= 90 s
# 3. physics / env.step / end-to-end PPO throughput at 1024, 4096, 8192 envs, GPU memory         <= 90 s
# 4. TRAIN_MIN (2) minutes of training at 4096 envs, paper defaults (PT from the first iteration,
#    AdpS, domain randomization, pushes) on the bundle's sample library; learning figures        <= 165 s
# mjlab's G1 tracking task is not timed here: mjlab pins another mujoco/mujoco-warp.
# PARTS="parity speed train" picks parts (a rerun can skip what passed). On a CPU, as the rehearsal
# does: DEVICE=cpu SIZES="4" TRAIN_ENVS=4 TRAIN_MIN=0.3
set -u
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
OUT=${OUT:-$(mktemp -d)}
DEVICE=${DEVICE:-cuda}
SIZES=${SIZES:-1024 4096 8192}
TRAIN_ENVS=${TRAIN_ENVS:-4096}
TRAIN_MIN=${TRAIN_MIN:-2}
PARTS=${PARTS:-parity speed train}
BUNDLE=${BUNDLE:-gpu_bundle/cp312}
STORE=${STUBBORN_GPU_STORE:-/tmp/stubborn_gpu}
WARP_DEVICE=$([ "$DEVICE" = cuda ] && echo cuda:0 || echo "$DEVICE")
mkdir -p "$OUT"
exec > >(tee -a "$OUT/gpu_check.log") 2>&1
start=$(date +%s)
part() { echo; echo "=== $1 ($(( $(date +%s) - start )) s elapsed)"; }
want() { case " $PARTS " in *" $1 "*) return 0 ;; *) return 1 ;; esac; }

part "machine"
if command -v nvidia-smi >/dev/null; then
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
    nvidia-smi --query-gpu=timestamp,memory.used,utilization.gpu --format=csv -l 1 >"$OUT/nvidia_smi.csv" &
    smi_pid=$!
else
    echo "no nvidia-smi (CPU run)"; smi_pid=
fi
$PY -c "import sys, torch; print('python', sys.version.split()[0], 'torch', torch.__version__, 'cuda', torch.cuda.is_available())"

part "1. install the bundle (run folders here: $(ls -d "$BUNDLE"/run* 2>/dev/null | tr '\n' ' '))"
timeout 120 $PY benchmarks/gpu_install.py install $(ls -d "$BUNDLE"/run* 2>/dev/null) --store "$STORE" \
    $([ "$DEVICE" = cuda ] && echo --require-cuda) || { echo "the bundle is not installed: nothing else can run"; exit 2; }
. "$STORE/env.sh"
$PY -c "import mujoco, mujoco_warp, warp, rsl_rl, tensordict, stubborn.motionlib.robot as r
print('mujoco', mujoco.__version__, 'warp', warp.__version__, 'urdf', r.load_robot_config().urdf_path)" \
    || { echo "the installed bundle does not import: nothing else can run"; exit 2; }

if want parity; then
    part "2. parity test on $WARP_DEVICE (compiles the kernels into the Warp cache)"
    STUBBORN_WARP_DEVICE=$WARP_DEVICE timeout 90 $PY -m pytest -x -p no:cacheprovider \
        "$(find tests -name test_backend_warp.py | head -1)" -k "not cli_trains" 2>&1 | tail -15
fi

if want speed; then
    part "3. throughput on $DEVICE"
    (cd benchmarks && timeout 90 $PY backend_speed.py --backend warp --device "$DEVICE" --num-envs $SIZES \
        --steps 40 --iterations 2 2>&1 | grep -v "^Module \|^\s*(\|^Actor\|^Critic\|MLP\|ELU\|Linear\|Normaliz\|Distribution\|^-\+$\|observation sets\|actor :\|critic :\|^\s*)$")
fi

if want train; then
    part "4. training $TRAIN_MIN min at $TRAIN_ENVS envs, paper defaults, the bundle's sample library"
    (cd benchmarks && timeout $(awk "BEGIN {print int($TRAIN_MIN * 60 + 45)}") $PY train_learning.py \
        --motions "$STORE/sample.h5" --run-dir "$OUT/run" --minutes "$TRAIN_MIN" --num-envs "$TRAIN_ENVS" \
        --set env.backend=warp --set "runner.device=$DEVICE" --set runner.save_interval=100000 2>&1 |
        grep -E "^it [0-9]+/|first .* iterations|time budget|wrote|Error|error" |
        awk 'NR <= 3 || /first|budget|wrote|rror/ {print; next} {last = $0} END {print last}')
    [ -f "$OUT/run/learning_curve.png" ] && mv "$OUT/run/learning_curve.png" "$OUT/"
    rm -rf "$OUT/run"  # checkpoints and logs: more files than the tool brings back
fi

if [ -n "$smi_pid" ]; then
    kill "$smi_pid"
    echo "nvidia-smi: peak memory used $(awk -F, 'NR > 1 {gsub(/[^0-9]/, "", $2); if ($2 > m) m = $2} END {print m}' "$OUT/nvidia_smi.csv") MiB"
fi
part "done: $(( $(date +%s) - start )) s in total"
