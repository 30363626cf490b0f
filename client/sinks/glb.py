"""Coloured point clouds as binary glTF 2.0 (.glb): one mesh with a POINTS primitive and COLOR_0.

Points come in the world frame of the stream (the first camera's frame, OpenCV axes: x right, y down,
z forward) and are written in glTF axes (x right, y up, z towards the viewer) by flipping y and z, so
glTF viewers (three.js, Blender, Gradio's Model3D) show the scene upright, seen from the first camera.
`read_glb_points` undoes the flip.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

_GLB_MAGIC = 0x46546C67  # "glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_FLOAT = 5126
_UNSIGNED_BYTE = 5121
_ARRAY_BUFFER = 34962
_MODE_POINTS = 0
# OpenCV (x right, y down, z forward) -> glTF (x right, y up, z backward): a rotation by pi about x.
OPENCV_TO_GLTF = np.array([1.0, -1.0, -1.0], dtype=np.float32)


def _pad(data: bytes, fill: bytes) -> bytes:
    return data + fill * (-len(data) % 4)


def write_glb_points(path: str | Path, points: np.ndarray, colors: np.ndarray) -> Path:
    """Write `points` [N, 3] (OpenCV axes) with `colors` [N, 3] uint8 RGB as a .glb point cloud in glTF axes."""
    points = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3) * OPENCV_TO_GLTF, dtype="<f4")
    colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    if len(points) != len(colors):
        raise ValueError(f"{len(points)} points but {len(colors)} colours")
    n = len(points)
    # glTF wants each vertex attribute element 4-byte aligned, so colours go as normalised RGBA8.
    rgba = np.concatenate([colors, np.full((n, 1), 255, np.uint8)], axis=1)
    pos_bytes, col_bytes = points.tobytes(), np.ascontiguousarray(rgba).tobytes()
    gltf: dict = {
        "asset": {"version": "2.0", "generator": "xstreamvggt_client"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "points"}],
    }
    binary = b""
    if n > 0:  # accessors must have count >= 1, so an empty cloud is a node without a mesh
        gltf["nodes"][0]["mesh"] = 0
        gltf["meshes"] = [{"primitives": [{"attributes": {"POSITION": 0, "COLOR_0": 1}, "mode": _MODE_POINTS}]}]
        gltf["buffers"] = [{"byteLength": len(pos_bytes) + len(col_bytes)}]
        gltf["bufferViews"] = [
            {"buffer": 0, "byteOffset": 0, "byteLength": len(pos_bytes), "target": _ARRAY_BUFFER},
            {"buffer": 0, "byteOffset": len(pos_bytes), "byteLength": len(col_bytes), "target": _ARRAY_BUFFER},
        ]
        gltf["accessors"] = [
            {
                "bufferView": 0,
                "componentType": _FLOAT,
                "count": n,
                "type": "VEC3",
                "min": points.min(axis=0).astype(float).tolist(),
                "max": points.max(axis=0).astype(float).tolist(),
            },
            {"bufferView": 1, "componentType": _UNSIGNED_BYTE, "normalized": True, "count": n, "type": "VEC4"},
        ]
        binary = _pad(pos_bytes + col_bytes, b"\x00")
    json_chunk = _pad(json.dumps(gltf, separators=(",", ":")).encode("utf-8"), b" ")
    chunks = struct.pack("<II", len(json_chunk), _CHUNK_JSON) + json_chunk
    if binary:
        chunks += struct.pack("<II", len(binary), _CHUNK_BIN) + binary
    path = Path(path)
    path.write_bytes(struct.pack("<III", _GLB_MAGIC, 2, 12 + len(chunks)) + chunks)
    return path


def read_glb_points(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read back a .glb written by `write_glb_points`: (points [N, 3] float32 in OpenCV axes, colors [N, 3] uint8)."""
    data = Path(path).read_bytes()
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != _GLB_MAGIC or version != 2 or length != len(data):
        raise ValueError(f"{path}: not a glTF 2.0 binary file")
    json_len, _ = struct.unpack_from("<II", data, 12)
    gltf = json.loads(data[20 : 20 + json_len])
    if "meshes" not in gltf:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    bin_start = 20 + json_len + 8
    views, accessors = gltf["bufferViews"], gltf["accessors"]
    attrs = gltf["meshes"][0]["primitives"][0]["attributes"]

    def read(index: int, dtype: str, width: int) -> np.ndarray:
        acc = accessors[index]
        view = views[acc["bufferView"]]
        flat = np.frombuffer(data, dtype=dtype, count=acc["count"] * width, offset=bin_start + view["byteOffset"])
        return flat.reshape(-1, width)

    points = read(attrs["POSITION"], "<f4", 3) * OPENCV_TO_GLTF  # the flip is its own inverse
    return points.astype(np.float32), read(attrs["COLOR_0"], "u1", 4)[:, :3].copy()
