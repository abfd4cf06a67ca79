"""Loads an s2smvs point cloud with a standard reader (trimesh, from PyPI) and checks
that every property of the output contract arrives intact.

    pip install trimesh
    python3 xtask/python/check_ply.py OUT_DIR/points.ply

Not a runtime dependency: `cargo xtask check-ply FILE` runs this script.
"""
import sys

import numpy as np
import trimesh


def main(path: str) -> int:
    cloud = trimesh.load(path, process=False)
    if not isinstance(cloud, trimesh.PointCloud):
        print(f"{path}: trimesh read a {type(cloud).__name__}, not a point cloud")
        return 1
    vertices = np.asarray(cloud.vertices)
    colors = np.asarray(cloud.colors)
    properties = cloud.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    names = properties.dtype.names if properties is not None else ()
    expected = ("x", "y", "z", "red", "green", "blue", "nx", "ny", "nz", "confidence")
    problems = []
    if names != expected:
        problems.append(f"properties {names}, expected {expected}")
    if len(vertices) == 0 or not np.isfinite(vertices).all():
        problems.append("no points, or non-finite positions")
    if properties is not None and names == expected:
        normals = np.stack([properties[n] for n in ("nx", "ny", "nz")], axis=1)
        lengths = np.linalg.norm(normals, axis=1)
        if not np.all((np.abs(lengths - 1) < 1e-3) | (lengths == 0)):
            problems.append("normals are neither unit nor zero")
        if not np.isfinite(properties["confidence"]).all():
            problems.append("non-finite confidence")
    print(
        f"{path}: {len(vertices)} points, bounds {vertices.min(axis=0).round(3)} .. {vertices.max(axis=0).round(3)}, "
        f"mean colour {colors[:, :3].mean(axis=0).round(1)}, trimesh {trimesh.__version__}"
    )
    for p in problems:
        print(f"{path}: {p}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
