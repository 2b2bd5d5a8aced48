#!/usr/bin/env bash
# GPU check of the fused kernels (run on a machine with an NVIDIA GPU and a CUDA torch).
# Builds torch_flatten._C WITH_CUDA, runs the kernel, Hessian-kernel and op tests (CUDA
# params included) and the CUDA benchmark.  Logs and results go to $OUT (default
# ./gpu_check_out).
# Usage: OUT=/some/dir bash scripts/gpu_check.sh
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-$PWD/gpu_check_out}"
mkdir -p "$OUT"
{ nvidia-smi; python -c "import torch; print(torch.__version__, torch.version.cuda, torch.cuda.is_available())"; } \
  >"$OUT/env.log" 2>&1
export MAX_JOBS="${MAX_JOBS:-8}"
FORCE_CUDA=1 pip install --no-build-isolation --no-deps -e . >"$OUT/build.log" 2>&1 \
  || { echo "build FAILED (see $OUT/build.log)"; tail -30 "$OUT/build.log"; exit 1; }
python -c "import torch, torch_flatten as tf; from torch_flatten import _ext; _ext.extension_loaded(); \
print('cuda_built', torch.ops.torch_flatten_C.cuda_built(), 'backend(cuda)', tf.backend('cuda'))" \
  | tee "$OUT/backend.log"
tests=(tests/test_kernels.py tests/test_hessian_kernel.py tests/test_ops.py)
python -m pytest "${tests[@]}" -q -rs >"$OUT/pytest.log" 2>&1; rc_test=$?
tail -5 "$OUT/pytest.log"
python scripts/bench_kernels.py --device cuda --json "$OUT/bench_cuda.json" \
  >"$OUT/bench_cuda.md" 2>&1; rc_bench=$?
cat "$OUT/bench_cuda.md"
echo "pytest rc=$rc_test bench rc=$rc_bench" | tee "$OUT/status.log"
exit $(( rc_test || rc_bench ))
