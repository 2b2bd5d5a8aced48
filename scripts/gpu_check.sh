#!/usr/bin/env bash
# GPU check of the fused kernels (run on a machine with an NVIDIA GPU and a CUDA torch).
# Builds torch_flatten._C WITH_CUDA, runs the kernel, Hessian-kernel and op tests (CUDA
# params included) and the CUDA benchmark of every kernel: sd_density,
# sd_density_backward, sd_energy_fused, sd_energy_and_grad, flip_free_step,
# sd_hessian_vector and sd_hessian_frames (the projected Newton eigensystem; its CUDA
# tests are the cuda params of tests/test_kernels.py -k frames).  The preconditioner's
# kernels (amg_smooth_down, amg_smooth_up, nd_order, ldl_factor, lu_solve) and the
# CPU Newton CG with that LU (newton_pcg) are CPU-only: the preconditioner runs on the CPU,
# and a CUDA solve runs its CG in torch.  So are the Hessian blocks of the direct Newton
# steps (sd_hessian_blocks), which only a CPU solve takes, and the least flip-free step
# (flip_free_step_min: on CUDA its op takes flip_free_step's minimum).  Logs and results go
# to $OUT (default ./gpu_check_out).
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
# Every kernel but the CPU-only ones must be registered under the CUDA key, or the CUDA
# tests would all skip.
python -c "import sys, torch, torch_flatten as tf; from torch_flatten import _ext; \
regs = {n: _ext.kernel(n, torch.device('cuda')) is not None for n in _ext.KERNELS \
        if n not in _ext.CPU_ONLY_KERNELS}; \
print('CUDA kernels', regs, 'backend(cuda)', tf.backend('cuda')); sys.exit(not all(regs.values()))" \
  >"$OUT/backend.log" 2>&1 || { cat "$OUT/backend.log"; echo "CUDA kernels missing"; exit 1; }
cat "$OUT/backend.log"
tests=(tests/test_kernels.py tests/test_hessian_kernel.py tests/test_ops.py)
python -m pytest "${tests[@]}" -q -rs >"$OUT/pytest.log" 2>&1; rc_test=$?
tail -5 "$OUT/pytest.log"
python scripts/bench_kernels.py --device cuda --ops energy,bound,frames --json "$OUT/bench_cuda.json" \
  >"$OUT/bench_cuda.md" 2>&1; rc_bench=$?
cat "$OUT/bench_cuda.md"
echo "pytest rc=$rc_test bench rc=$rc_bench" | tee "$OUT/status.log"
exit $(( rc_test || rc_bench ))
