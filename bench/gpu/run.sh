#!/usr/bin/env bash
# One-shot GPU benchmark (see bench/gpu/bench_gpu.py): the 1B model with random bf16 weights at 518x392,
# xstream INT4 L_max 2048, 1/8/32 sessions in process and 8 through the gRPC server, eager vs compiled:
# frames/s, p50/p99 latency, peak memory against the prediction, and the host's launches per step.
# Finishes within ~8 minutes on one H100 (a 450 s budget, shared out per row: a row that runs out of its share
# stops and says so) and writes bench/results/gpu.md.
#
#   bench/gpu/run.sh            # on a CUDA machine
#   bench/gpu/run.sh --smoke    # tiny preset on CPU (or GPU): checks the script end to end, writes gpu_smoke.md
#   extra flags: --budget-s S, --no-compile, --device cuda:N, --compile-mode default|reduce-overhead|max-autotune,
#                --backend inductor|aot_eager|eager
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
python="${PYTHON:-}"
if [[ -z "$python" ]]; then
  if [[ -x "$repo/.venv/bin/python" ]]; then python="$repo/.venv/bin/python"; else python="python3"; fi
fi
cd "$repo"
exec "$python" "$here/bench_gpu.py" "$@"
