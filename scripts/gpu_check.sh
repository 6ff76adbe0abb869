#!/usr/bin/env bash
# The one-shot GPU check, in two halves: the `cuda` build here (the GPU machine has no crates registry),
# the measurements there (≤ 10 minutes on an H100).
#
#   scripts/gpu_check.sh build   # on this machine: the cuda binaries, stripped, packed into
#                                # runs/gpu/bundle.tar.xz (the device tool's carry limit is 64 MiB)
#   scripts/gpu_check.sh run     # on the GPU machine (carry runs/gpu): writes $OUT (or runs/gpu/out):
#                                # gpu_check.log, rows.jsonl (bench_act / finetune_bench lines), nvidia-smi.txt
#
# What `run` does, most important first, each step under its own timeout and all of them inside one deadline
# (GPU_CHECK_SECONDS, default 540: the device tool stops a command at 600), so that one hang cannot eat the
# budget and the log always ends with what was skipped:
#   1. GPU-vs-CPU agreement: ACT and MAQ-ACT loss and every gradient on cuda vs the CPU path; bf16 ResNet18.
#   2. ACT / MAQ-ACT at LeRobot's default geometry (480×640, width 512, chunk 100): chunk latency (batch 1)
#      and a training step at batch 8, in f32 and with a bf16 ResNet18; the same machine's CPU beside it.
#   3. The command on the GPU: scripted demos with a 64×80 camera → `maq train --device cuda --dtype bf16`
#      (LeRobot's image config) → `maq eval --device cuda` → `maq serve --device cuda` and one request.
#   4. OpenVLA-OFT: the tiny, mid and 7B LIBERO geometries, chunk inference and a LoRA step in bf16.
#   5. The build with NCCL and cuDNN, where the machine has both (its PyTorch's wheels do): NCCL's sums and
#      broadcasts in a group of one (two ranks where there are two GPUs), then steps 1 and 2 with cuDNN's
#      convolutions.
set -euo pipefail
cd "$(dirname "$0")/.."
bundle=runs/gpu/bundle.tar.xz

# candle links cudarc's libraries at build time (`dynamic-linking`): cuBLAS, cuRAND and NVRTC from PyPI's
# CUDA 13.0 wheels, and a stub of the driver's libcuda.so.1 (every function cudarc declares, returning an
# error: it is never shipped; the GPU machine's driver provides the real one). Run time then needs a
# driver for CUDA 13 and the CUDA 13 libraries on the GPU machine (`run` checks with ldd first).
link_libraries() {
  local site="$CUDA_ROOT/lib"
  if [ ! -e "$site/libcublas.so.13" ]; then
    .venv-cuda/bin/pip install -q "nvidia-cublas==13.0.*" "nvidia-cuda-nvrtc==13.0.*" "nvidia-curand==10.4.*"
  fi
  local dir="$CUDA_ROOT/link"
  mkdir -p "$dir"
  for lib in cublas.so.13 cublasLt.so.13 curand.so.10 nvrtc.so.13 cudart.so.13; do
    ln -sf "$site/lib$lib" "$dir/lib${lib%%.so*}.so"
  done
  if [ ! -e "$dir/libcuda.so" ]; then
    local cudarc
    cudarc=$(cargo metadata --format-version 1 --features cuda | python3 -c 'import json, sys; print(next(p["manifest_path"] for p in json.load(sys.stdin)["packages"] if p["name"] == "cudarc"))')
    grep -oE 'fn cu[A-Za-z0-9_]+\(' "$(dirname "$cudarc")/src/driver/sys/mod.rs" | sort -u |
      sed -E 's/fn (cu[A-Za-z0-9_]+)\(/int \1(void) { return 999; }/' > "$dir/libcuda_stub.c"
    cc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$dir/libcuda.so" "$dir/libcuda_stub.c"
  fi
  # cc searches LIBRARY_PATH for -l: the link step finds them without a RUSTFLAGS change (which would
  # rebuild every crate).
  export LIBRARY_PATH="$dir${LIBRARY_PATH:+:$LIBRARY_PATH}"
}

# cuDNN 9 and NCCL 2 from PyPI (wheels of 475 and 200 MiB), to link the cudnn + nccl build against; it runs
# only where the GPU machine has both of its own: their libraries (libcudnn_graph alone is 142 MiB) cannot
# be carried.
link_cudnn_nccl() {
  local nvidia="$CUDA_ROOT/.."
  if [ ! -e "$nvidia/cudnn/lib/libcudnn.so.9" ]; then
    .venv-cuda/bin/pip install -q --no-deps "nvidia-cudnn-cu13==9.29.*"
  fi
  if [ ! -e "$nvidia/nccl/lib/libnccl.so.2" ]; then
    .venv-cuda/bin/pip install -q --no-deps "nvidia-nccl-cu13==2.28.*"
  fi
  ln -sf "$(realpath "$nvidia/cudnn/lib/libcudnn.so.9")" "$CUDA_ROOT/link/libcudnn.so"
  ln -sf "$(realpath "$nvidia/nccl/lib/libnccl.so.2")" "$CUDA_ROOT/link/libnccl.so"
}

# The folders that hold CUDA 13's libraries on this machine, colon-separated: a toolkit's, and PyPI's wheels
# (`nvidia/<name>/lib`) in whatever Python environments are here; the GPU image's PyTorch keeps cuBLAS,
# cuDNN and NCCL as wheels in its own virtual environment, which the python3 on the PATH names.
library_dirs() {
  local wheels=(/usr/local/lib/python3*/*-packages/nvidia /usr/lib/python3*/*-packages/nvidia /opt/*/.venv/lib/python3*/site-packages/nvidia)
  local root
  for root in $(python3 -c 'import nvidia; print(" ".join(nvidia.__path__))' 2> /dev/null) "${wheels[@]}"; do
    ls -d "$root"/*/lib 2> /dev/null || true
  done | cat <(ls -d /usr/local/cuda*/lib64 /usr/local/cuda*/targets/x86_64-linux/lib 2> /dev/null) - |
    awk '!seen[$0]++' | tr '\n' ':'
}

# The executables a cargo command built (`--message-format=json` on its standard input), as `name path` lines.
executables() {
  python3 -c 'import json, sys
for j in map(json.loads, sys.stdin):
    if j.get("executable"):
        print(j["target"]["name"], j["executable"])'
}

build() {
  # shellcheck source=scripts/cuda_env.sh
  source scripts/cuda_env.sh
  link_libraries
  # The same package and feature selection for both commands: another one (`-p maq-openvla-oft` alone,
  # say) would rebuild every dependency.
  local packages=(-p maq-cli -p maq-openvla-oft -p maq-act --features cuda)
  local built
  built=$({
    cargo build --release "${packages[@]}" --bin maq --example bench_act --example finetune_bench --message-format=json
    cargo test --release --no-run "${packages[@]}" --test gradients --message-format=json
  } | executables)
  echo "$built"
  exe() { echo "$built" | awk -v n="$1" '$1 == n { print $2 }' | tail -1; }
  local stage
  stage=$(mktemp -d)
  strip -o "$stage/maq" "$(exe maq)"
  strip -o "$stage/bench_act" "$(exe bench_act)"
  strip -o "$stage/finetune_bench" "$(exe finetune_bench)"
  strip -o "$stage/act_gradients" "$(exe gradients)"
  cp "$CUDA_ROOT/lib/libcudart.so.13" "$stage/" # 0.7 MB; cuBLAS (0.6 GB with cuBLASLt) and cuRAND must be there
  # The NCCL collectives' test, and the bench and the agreement test with cuDNN's convolutions: one build with
  # both (`--features cudnn,nccl`; the feature change rebuilds candle and everything above it).
  link_cudnn_nccl
  built=$({
    cargo build --release "${packages[@]}" --features cudnn,nccl --example bench_act --message-format=json
    cargo test --release --no-run "${packages[@]}" --features cudnn,nccl --test gradients --test parallel --message-format=json
  } | executables)
  echo "$built"
  strip -o "$stage/bench_act_cudnn" "$(exe bench_act)"
  strip -o "$stage/act_gradients_cudnn" "$(exe gradients)"
  strip -o "$stage/process_groups_nccl" "$(exe parallel)"
  mkdir -p runs/gpu
  tar -cJf "$bundle" -C "$stage" .
  rm -rf "$stage"
  local mib=$(( $(stat -c %s "$bundle") / 1048576 ))
  echo "$bundle: $mib MiB"
  if [ "$mib" -ge 64 ]; then
    echo "over the 64 MiB carry limit" >&2
    exit 1
  fi
}

run() {
  local out=${OUT:-runs/gpu/out}
  mkdir -p "$out"
  local bin
  bin=$(mktemp -d)
  # tar needs the xz program for the bundle; Python's lzma unpacks it where that is missing.
  tar -xJf "$bundle" -C "$bin" 2> /dev/null ||
    python3 -c 'import sys, tarfile; tarfile.open(sys.argv[1]).extractall(sys.argv[2], filter="data")' "$bundle" "$bin"
  local log="$out/gpu_check.log" rows="$out/rows.jsonl"
  : > "$rows"
  step() { echo "== $(date +%T) $*" | tee -a "$log"; }
  local deadline=$((SECONDS + ${GPU_CHECK_SECONDS:-540}))
  # Runs a command under a timeout (cut to what is left before the deadline), its output to the log; a
  # failure is logged, and the check goes on.
  check() {
    local limit=$1 left=$((deadline - SECONDS))
    shift
    if [ "$left" -lt 20 ]; then
      echo "SKIPPED (out of time): $*" | tee -a "$log"
      return
    fi
    timeout "$((limit < left ? limit : left))" "$@" 2>&1 | tee -a "$log" || echo "FAILED ($?): $*" | tee -a "$log"
  }
  nvidia-smi > "$out/nvidia-smi.txt" 2>&1 || true
  local dirs
  dirs=$(library_dirs)
  export LD_LIBRARY_PATH="$bin:${dirs}${LD_LIBRARY_PATH:-}"
  if ldd "$bin/maq" | grep -q "not found"; then
    step "the cuda binaries cannot load here (built for CUDA 13.0; the driver must support CUDA 13):"
    ldd "$bin/maq" | grep "not found" | tee -a "$log"
    head -12 "$out/nvidia-smi.txt" | tee -a "$log"
    exit 1
  fi
  step "GPU: $(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo unknown)"
  step "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores"

  step "1. GPU vs CPU agreement (loss and every gradient; bf16 backbone)"
  check 180 "$bin/act_gradients" the_gpu_path_matches_the_cpu_path --nocapture --test-threads 1

  step "2. ACT / MAQ-ACT at the default geometry"
  for dtype in f32 bf16; do
    check 120 "$bin/bench_act" default infer both 20 1 cuda "$dtype"
    check 180 "$bin/bench_act" default train both 10 8 cuda "$dtype"
  done
  RAYON_NUM_THREADS=$(nproc) check 120 "$bin/bench_act" default infer both 5 1 cpu f32

  step "3. maq train / eval / serve on the GPU"
  local work
  work=$(mktemp -d)
  check 120 "$bin/maq" data generate --out "$work/demos.mcap" --episodes 10 --image 64x80
  check 240 "$bin/maq" train --backbone act --config configs/act_aloha_images.json --dataset "$work/demos.mcap" \
    --steps 300 --batch-size 8 --checkpoint-every 300 --device cuda --dtype bf16 --out "$work/act"
  check 180 "$bin/maq" eval --checkpoint "$work/act" --episodes 4 --device cuda --dtype bf16 --out "$work/eval"
  if [ ! -d "$work/act/checkpoints" ] || [ $((deadline - SECONDS)) -lt 60 ]; then
    echo "SKIPPED (no checkpoint, or out of time): maq serve" | tee -a "$log"
  else
    "$bin/maq" serve --checkpoint "$work/act" --port 8731 --device cuda >> "$log" 2>&1 &
    local server=$!
    sleep 15
    if command -v python3 > /dev/null; then
      check 60 python3 scripts/serve_smoke.py 8731 state=8 environment_state=8 images.top=64x80x3
    else
      step "no python3 here: serve started, request not sent"
    fi
    kill "$server" 2> /dev/null || true
    wait "$server" 2> /dev/null || true
  fi

  step "4. OpenVLA-OFT: tiny, mid and the 7B LIBERO geometry, bf16"
  for preset in tiny mid libero; do
    check 150 "$bin/finetune_bench" --device cuda --dtype bf16 --preset "$preset" --batch 1 --steps 3
  done

  step "5. NCCL, and steps 1 and 2 with cuDNN's convolutions (where this machine has NCCL 2 and cuDNN 9)"
  if ldd "$bin/process_groups_nccl" "$bin/bench_act_cudnn" | grep -q "not found"; then
    ldd "$bin/process_groups_nccl" "$bin/bench_act_cudnn" | grep "not found" | sort -u | tee -a "$log"
    step "skipped: no NCCL 2 or cuDNN 9 here"
  else
    check 90 "$bin/process_groups_nccl" --nocapture --test-threads 1
    check 180 "$bin/act_gradients_cudnn" the_gpu_path_matches_the_cpu_path --nocapture --test-threads 1
    for dtype in f32 bf16; do
      check 120 "$bin/bench_act_cudnn" default infer both 20 1 cuda "$dtype"
      check 180 "$bin/bench_act_cudnn" default train both 10 8 cuda "$dtype"
    done
  fi
  grep -h '^{' "$log" > "$rows" || true
  step "done"
}

case "${1:-}" in
  build) build ;;
  run) run ;;
  *)
    echo "usage: scripts/gpu_check.sh build|run" >&2
    exit 2
    ;;
esac
