# Source this to build `--features cuda` without a system CUDA toolkit: nvcc and the CUDA headers from
# PyPI's CUDA 13.0 wheels in .venv-cuda (created on first use; Debian has no CUDA toolkit). The build
# needs no GPU: cudarc loads the driver's libcuda at run time.
#   source scripts/cuda_env.sh && cargo build --release --features cuda
_maq_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ ! -x "$_maq_root/.venv-cuda/lib/python3.11/site-packages/nvidia/cu13/bin/nvcc" ]; then
  python3.11 -m venv "$_maq_root/.venv-cuda"
  "$_maq_root/.venv-cuda/bin/pip" install -q "nvidia-cuda-nvcc==13.0.*" "nvidia-cuda-runtime==13.0.*" \
    "nvidia-cuda-crt==13.0.*" "nvidia-nvvm==13.0.*" "nvidia-cuda-cccl==13.0.*"
fi
export CUDA_ROOT="$_maq_root/.venv-cuda/lib/python3.11/site-packages/nvidia/cu13"
export CUDA_PATH="$CUDA_ROOT"
export PATH="$CUDA_ROOT/bin:$PATH"
# The H100/H200 the project is lent (sm_90); cudarc 0.19 does not know CUDA 13.5's version yet.
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
unset _maq_root
