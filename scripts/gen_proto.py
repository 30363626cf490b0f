"""Regenerate the committed Python gRPC stubs from `proto/`.

    python scripts/gen_proto.py            # writes client/v1/*_pb2*.py(i) in the repo
    python scripts/gen_proto.py --out DIR  # writes them under DIR/client/v1 (the test compares the two)

Uses grpcio-tools' bundled protoc (`-I proto --python_out --grpc_python_out --pyi_out`),
so the output depends only on the grpcio-tools version pinned in the `dev` extra. The stubs live in
the client package (`xstreamvggt_client.v1`, shipped by the torch-free client distribution), so the
one import protoc writes by the proto's path (`from xstreamvggt.v1 import ...` in `*_pb2_grpc.py`)
is pointed there.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PROTO_ROOT = REPO / "proto"
# proto path prefix -> the package folder (relative to the repo) and import name its stubs get
STUB_PACKAGES = {"xstreamvggt/v1/": ("client/v1", "xstreamvggt_client.v1")}


def proto_files() -> list[str]:
    """Every .proto under proto/, relative to it, sorted (stable generation order)."""
    return sorted(str(p.relative_to(PROTO_ROOT)) for p in PROTO_ROOT.rglob("*.proto"))


def generate(out: Path) -> list[Path]:
    """Run protoc, then write the stubs under `out` at their package folder; return the files."""
    import grpc_tools
    from grpc_tools import protoc

    include = Path(grpc_tools.__file__).parent / "_proto"  # google/protobuf/*.proto
    files = proto_files()
    generated = []
    with tempfile.TemporaryDirectory() as tmp:
        args = ["protoc", f"-I{PROTO_ROOT}", f"-I{include}", f"--python_out={tmp}",
                f"--grpc_python_out={tmp}", f"--pyi_out={tmp}", *[str(PROTO_ROOT / f) for f in files]]
        rc = protoc.main(args)
        if rc != 0:
            raise RuntimeError(f"protoc failed with status {rc}")
        for f in files:
            prefix = next(p for p in STUB_PACKAGES if f.startswith(p))
            folder, module = STUB_PACKAGES[prefix]
            old_module = prefix.rstrip("/").replace("/", ".")
            stem = f[: -len(".proto")]
            for suffix in ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py"):
                text = (Path(tmp) / f"{stem}{suffix}").read_text()
                text = text.replace(f"from {old_module} import ", f"from {module} import ")
                target = out / folder / f"{Path(stem).name}{suffix}"
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_text(text)
                generated.append(target)
    return generated


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO, help="output root (default: the repo)")
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
