#!/usr/bin/env bash
# The GPU benchmarks of docs/benchmarks.md, each under its own time limit, JSON into $OUT_DIR.
#
#   scripts/gpu_benchmarks.sh OUT_DIR [part ...]
#
# Parts: physics_evaluate, ik, stability, evaluate_stability, evaluate (with --stages), evaluate_one_chunk
# (all 10,000 poses in one compacted chunk), evaluate_all_rounds (one chunk, the accelerators' defaults),
# evaluate_batch (the same, the batch alone: no per-pose loop, no stages), evaluate_all_rounds_fixed (the same with the fixed-trip IK loop), evaluate_old_forms (chunks of 2048, one
# round per call: the code before session 11), evaluate_command_buffers (one chunk, XLA's command buffers
# with on-device loops), physics_evaluate_command_buffers (physics_evaluate with them), stability_tail (one
# planner-sized rollout call, MJX with its tail on C at 0, 256 and 2048; needs out/bench_inputs), plan, evaluate_stability_big (chunks of 5000),
# pose (default: physics_evaluate plan evaluate; pose needs OpenCV). Wheels found in .whl/ (and .cvwhl/) are installed into /tmp/site first, for a
# machine that has JAX and PyTorch but not MuJoCo or OpenCV (see docs/benchmarks.md).
set -u
out=${1:?usage: scripts/gpu_benchmarks.sh OUT_DIR [part ...]}
shift
parts=${*:-physics_evaluate plan evaluate}
mkdir -p "$out"
for d in .whl .cvwhl; do
  if compgen -G "$d/*.whl" >/dev/null; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "$d"/*.whl \
      >/dev/null 2>&1 || echo "installing $d failed"
  fi
done
export PYTHONPATH="$PWD:/tmp/site${PYTHONPATH:+:$PYTHONPATH}"
export XLA_FLAGS="${XLA_FLAGS:---xla_gpu_triton_gemm_any=true}"
# No display or EGL there; MuJoCo skips its renderers (the benchmarks here do not render).
export MUJOCO_GL="${MUJOCO_GL:-disable}"
# Logs are read after a timeout kill too: do not let Python hold them in its buffers.
export PYTHONUNBUFFERED=1
# Compiled programs survive between calls on a warm machine (out/ is git-ignored).
export JAXREORIENT_JAX_CACHE="${JAXREORIENT_JAX_CACHE:-$PWD/out/jax_cache_gpu}"
# Full float32 matmuls (XLA on GPUs otherwise may use TF32, about 1e-3 relative: millimetres of FK error).
export JAX_DEFAULT_MATMUL_PRECISION="${JAX_DEFAULT_MATMUL_PRECISION:-highest}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null
echo "cpus: $(nproc)"
python3 -c "import jax; print('jax', jax.__version__, jax.devices())"

# XLA's command buffers (CUDA graphs) with on-device while loops and conditionals: a loop's
# predicate is then not read back by the host every iteration (the MJX solver's and the IK's loops).
command_buffers="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"

run() {  # run NAME LIMIT_S CMD...  (PART_LIMIT_S overrides every part's limit)
  local name=$1 limit=${PART_LIMIT_S:-$2}
  shift 2
  echo "=== $name (limit ${limit} s)"
  local t0=$SECONDS
  timeout "$limit" "$@" >"$out/$name.log" 2>&1
  echo "rc=$? in $((SECONDS - t0)) s"
  grep -v -i "warning" "$out/$name.log" | tail -n 30
}

for p in $parts; do
  case $p in
    plan) run plan 150 python3 scripts/bench_plan.py --poses 8 --batch 1024 --repeats 2 --physics-samples 8 \
      --json "$out/bench_plan_gpu.json" ;;
    physics_evaluate) run physics_evaluate 400 python3 scripts/physics_evaluate.py --poses 10000 --chunk 10000 \
      --samples 8 --backend mjx --no-score --json "$out/physics_evaluate_gpu.json" ;;
    evaluate) run evaluate 400 python3 scripts/bench_evaluate.py --poses 10000 --chunk 2048 --sequential 16 --repeats 3 --stages \
      --json "$out/bench_evaluate_gpu.json" ;;
    evaluate_one_chunk) run evaluate_one_chunk 400 python3 scripts/bench_evaluate.py --poses 10000 --chunk 10000 \
      --sequential 16 --repeats 3 --stages --json "$out/bench_evaluate_one_chunk_gpu.json" ;;
    evaluate_all_rounds) run evaluate_all_rounds 220 python3 scripts/bench_evaluate.py --poses 10000 --chunk 10000 \
      --sequential 16 --repeats 3 --stages --json "$out/bench_evaluate_all_rounds_gpu.json" ;;
    evaluate_batch) run evaluate_batch 200 python3 scripts/bench_evaluate.py --poses 10000 --chunk 10000 \
      --sequential 0 --repeats 3 --json "$out/bench_evaluate_batch_gpu.json" ;;
    evaluate_all_rounds_fixed) run evaluate_all_rounds_fixed 200 python3 scripts/bench_evaluate.py --poses 10000 --chunk 10000 \
      --sequential 0 --repeats 3 --ik-loop fixed --json "$out/bench_evaluate_all_rounds_fixed_gpu.json" ;;
    evaluate_old_forms) run evaluate_old_forms 200 python3 scripts/bench_evaluate.py --poses 10000 --chunk 2048 \
      --sequential 0 --repeats 2 --stages --ik-loop while --rounds one --json "$out/bench_evaluate_old_forms_gpu.json" ;;
    evaluate_command_buffers) XLA_FLAGS="$XLA_FLAGS $command_buffers" \
      run evaluate_command_buffers 200 python3 scripts/bench_evaluate.py --poses 10000 --chunk 10000 \
      --sequential 16 --repeats 3 --stages --json "$out/bench_evaluate_command_buffers_gpu.json" ;;
    physics_evaluate_command_buffers) XLA_FLAGS="$XLA_FLAGS $command_buffers" \
      run physics_evaluate_command_buffers 400 python3 scripts/physics_evaluate.py --poses 10000 --chunk 10000 \
      --samples 8 --backend mjx --no-score --json "$out/physics_evaluate_command_buffers_gpu.json" ;;
    evaluate_stability) run evaluate_stability 170 python3 scripts/bench_evaluate.py --poses 10000 --chunk 2048 \
      --sequential 0 --stability mjx --json "$out/bench_evaluate_stability_gpu.json" ;;
    stability) run stability 150 python3 scripts/bench_stability.py --inputs out/bench_inputs --object juice_box \
      --placements 32768 --samples 4 --repeats 2 --plain --json "$out/bench_stability_gpu.json" ;;
    stability_tail) [ -f out/bench_inputs/drill.xml ] || { echo "stability_tail: out/bench_inputs/drill.xml is missing: run python scripts/bench_stability.py --object drill --export-inputs out/bench_inputs here and carry out/bench_inputs"; continue; }
      run stability_tail 200 python3 scripts/bench_stability.py --inputs out/bench_inputs --object drill \
      --placements 1024 --samples 8 --repeats 3 --mjx-tail 0,256,2048 --json "$out/bench_stability_tail_gpu.json" ;;
    evaluate_stability_big) run evaluate_stability_big 170 python3 scripts/bench_evaluate.py --poses 10000 --chunk 5000 \
      --sequential 0 --stability mjx --json "$out/bench_evaluate_stability_big_gpu.json" ;;
    ik) run ik 100 python3 scripts/bench_ik.py --device gpu --batches 1,100,1000,10000 --repeats 5 --budget-s 8 \
      --json "$out/bench_ik_gpu.json" ;;
    pose) run pose 300 python3 scripts/bench_pose.py --skip-frames --batches 1,64,1024 --ransac-batch 32,64 \
      --solvers epnp,p3p --stages --json "$out/bench_pose_gpu.json" ;;
    *) echo "unknown part $p" ;;
  esac
done
