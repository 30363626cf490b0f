"""Camera trajectories in the TUM RGB-D format."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from xstreamvggt_client.sinks.camera import camera_to_world, rotation_to_quaternion


def tum_lines(timestamps: np.ndarray, extrinsics: np.ndarray) -> list[str]:
    """One `timestamp tx ty tz qx qy qz qw` line per camera-from-world `extrinsics` [S, 3, 4].

    The pose written is camera-to-world (camera centre and orientation in the first camera's frame);
    timestamps are seconds.
    """
    lines = []
    for ts, E in zip(np.asarray(timestamps, dtype=np.float64), np.asarray(extrinsics), strict=False):
        R, t = camera_to_world(E)
        q = rotation_to_quaternion(R)
        lines.append(f"{ts:.6f} " + " ".join(f"{v:.9g}" for v in (*t, *q)))
    return lines


def write_tum_trajectory(path: str | Path, timestamps: np.ndarray, extrinsics: np.ndarray) -> Path:
    """Write a TUM trajectory file (one line per frame, no header, so line count == frame count)."""
    path = Path(path)
    path.write_text("\n".join(tum_lines(timestamps, extrinsics)) + "\n")
    return path


def read_tum_trajectory(path: str | Path) -> np.ndarray:
    """[S, 8] float64 rows (timestamp, tx, ty, tz, qx, qy, qz, qw); '#' lines are skipped."""
    rows = [
        [float(v) for v in line.split()]
        for line in Path(path).read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 8)
