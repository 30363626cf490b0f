#!/usr/bin/env bash
# Wheels for a GPU machine that cannot reach a package index (bench/gpu/README.md): the gRPC stack at the
# versions this checkout's .venv runs (the committed stubs need protobuf and grpcio at least as new as the
# protoc and grpcio-tools that generated them; a GPU image's own are often older, and it may lack the
# health and reflection services), built for the GPU machine's Python (default 3.12, x86-64).
# Downloads into .whl/ (git-ignored); bench/gpu/run.sh installs what it finds there before it runs.
#
#   bench/gpu/wheels.sh                 # for Python 3.12
#   PY_VERSION=3.11 bench/gpu/wheels.sh
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
python="${PYTHON:-$repo/.venv/bin/python}"
py_version="${PY_VERSION:-3.12}"
dest="$repo/.whl"
packages=(grpcio grpcio-health-checking grpcio-reflection protobuf googleapis-common-protos)
if [[ ! -x "$python" ]]; then
  echo "bench/gpu/wheels.sh: no $python; run 'make setup' first (the versions are read from it)" >&2
  exit 2
fi
pins=()
for name in "${packages[@]}"; do
  pins+=("$name==$("$python" -c "import importlib.metadata as m, sys; print(m.version(sys.argv[1]))" "$name")")
done
rm -rf "$dest" && mkdir -p "$dest"
platforms=()
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 manylinux1_x86_64; do
  platforms+=(--platform "$p")
done
"$python" -m pip download -q --no-deps --only-binary=:all: --python-version "$py_version" --implementation cp \
  "${platforms[@]}" -d "$dest" "${pins[@]}"
echo "bench/gpu/wheels.sh: ${pins[*]} for Python $py_version in .whl/ ($(du -sh "$dest" | cut -f1))"
