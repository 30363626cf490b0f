#!/usr/bin/env bash
# One-shot GPU benchmark (see bench/gpu/bench_gpu.py): the 1B model with random bf16 weights at 518x392,
# xstream INT4 L_max 2048, 1/8/32 sessions in process and 8 through the gRPC server, eager vs compiled:
# frames/s, p50/p99 latency, peak memory against the prediction, and the host's launches per step.
# Finishes within ~8 minutes on one H100 (a 450 s budget, shared out per row: a row that runs out of its share
# stops and says so) and writes bench/results/gpu.md and gpu.png (XSV_BENCH_RESULTS=DIR: into DIR), rewritten after
# every row, so a run cut short keeps the rows it finished. How to run it on a lent machine: README.md here.
#
#   bench/gpu/run.sh            # on a CUDA machine
#   bench/gpu/run.sh --smoke    # tiny preset on CPU (or GPU): checks the script end to end, writes gpu_smoke.md
#   extra flags: --budget-s S, --hard-limit-s S (the watchdog, 560; 0: none), --no-compile, --device cuda:N,
#                --compile-mode default|reduce-overhead|max-autotune,
#                --backend inductor|aot_eager|eager
#
# Python: $PYTHON, else this checkout's .venv, else python3. The checkout need not be installed: without an
# installed xstreamvggt the repository root and server/, client/ under their import names go on PYTHONPATH.
# Where the gRPC server does not import (an old protobuf or grpcio, no grpcio-health-checking), the wheels in
# .whl/ (bench/gpu/wheels.sh, for a machine without a package index) are installed first, outside site-packages.
set -euo pipefail
# the run's start, before the checks and installs below: bench_gpu.py's watchdog and log clock count from it
export XSV_BENCH_STARTED="${XSV_BENCH_STARTED:-$(date +%s.%N)}"
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
python="${PYTHON:-}"
if [[ -z "$python" ]]; then
  if [[ -x "$repo/.venv/bin/python" ]]; then python="$repo/.venv/bin/python"; else python="python3"; fi
fi
cd "$repo"
if ! "$python" -c "import xstreamvggt, xstreamvggt_server, xstreamvggt_client" 2>/dev/null; then
  names="${TMPDIR:-/tmp}/xsv-bench-import-names"
  mkdir -p "$names"
  ln -sfn "$repo/server" "$names/xstreamvggt_server"
  ln -sfn "$repo/client" "$names/xstreamvggt_client"
  export PYTHONPATH="$repo:$names${PYTHONPATH:+:$PYTHONPATH}"
fi
# the gRPC stack, where the server does not import without it (the gRPC rows say so if it still does not)
if ! "$python" -c "import xstreamvggt_server.main" 2>/dev/null && compgen -G "$repo/.whl/*.whl" >/dev/null; then
  site="${TMPDIR:-/tmp}/xsv-bench-site"
  if "$python" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$site" \
      "$repo"/.whl/*.whl; then
    export PYTHONPATH="$site:$PYTHONPATH"
  else
    echo "bench/gpu/run.sh: the wheels in .whl/ do not install here (made for another Python? see bench/gpu/wheels.sh)" >&2
  fi
fi
# compiled kernels kept in the checkout (git-ignored build/): a second run on the same machine loads the
# graphs the first compiled instead of compiling them again (each compile row's note counts them)
export TORCHINDUCTOR_CACHE_DIR="${TORCHINDUCTOR_CACHE_DIR:-$repo/build/compile-cache}"
exec "$python" "$here/bench_gpu.py" "$@"
