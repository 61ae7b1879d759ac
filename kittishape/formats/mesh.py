"""Triangle meshes: binary PLY (vertices, normals, faces) and Wavefront OBJ, written atomically.

PLY layout (what :func:`write_mesh_ply` writes and :func:`read_mesh_ply` reads)::

    element vertex V: float x y z [nx ny nz]
    element face T:   list uchar int vertex_indices   (counter-clockwise seen from outside)

Both open in open3d (``read_triangle_mesh``), MeshLab and Blender. OBJ is written with
``v`` / ``vn`` lines and ``f a//a b//b c//c`` faces (1-based); it is read by open3d and by
:func:`kittishape.datasets.meshes.read_obj`.
"""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np

from kittishape.errors import UserError
from kittishape.formats.atomic import atomic_write_bytes


def write_mesh_ply(path: Path, vertices: np.ndarray, triangles: np.ndarray,
                   normals: np.ndarray | None = None, comments: tuple[str, ...] = ()) -> None:
    """Write a mesh as a binary little-endian PLY.

    Args:
        vertices: (V, 3); triangles: (T, 3) indices into them; normals: (V, 3) or None.
    """
    v = np.ascontiguousarray(vertices, "<f4").reshape(-1, 3)
    t = np.ascontiguousarray(triangles, "<i4").reshape(-1, 3)
    if len(t) and (t.min() < 0 or t.max() >= len(v)):
        raise ValueError("write_mesh_ply: a face index is out of range")
    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
    head = ["ply", "format binary_little_endian 1.0", *(f"comment {c}" for c in comments),
            f"element vertex {len(v)}", *(f"property float {p}" for p in props),
            f"element face {len(t)}", "property list uchar int vertex_indices", "end_header"]
    vert = v if normals is None else np.hstack(
        [v, np.ascontiguousarray(normals, "<f4").reshape(-1, 3)])
    face = np.zeros(len(t), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = t
    atomic_write_bytes(Path(path), ("\n".join(head) + "\n").encode()
                       + np.ascontiguousarray(vert, "<f4").tobytes() + face.tobytes())


def read_mesh_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float32 and triangles (T, 3) int64 of a PLY written by
    :func:`write_mesh_ply` (binary little-endian, float vertex properties, triangles).

    Raises:
        UserError: unreadable, not such a PLY, or truncated.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise UserError(f"{path}: cannot read the mesh ({e.strerror or e})") from None
    m = re.search(rb"(?m)^end_header\r?\n", raw)
    if not raw.startswith(b"ply") or m is None:
        raise UserError(f"{path}: not a PLY file")
    lines = raw[: m.start()].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise UserError(f"{path}: not a binary little-endian PLY")
    nv = nf = None
    props: list[str] = []
    current = None
    for line in lines:
        p = line.split()
        if p[:1] == ["element"] and len(p) == 3:
            current = p[1]
            if current == "vertex":
                nv = int(p[2])
            elif current == "face":
                nf = int(p[2])
        elif p[:1] == ["property"] and current == "vertex":
            if p[1] != "float":
                raise UserError(f"{path}: vertex property {p[-1]} is not a float")
            props.append(p[-1])
        elif p[:1] == ["property"] and current == "face" and p[1:4] != ["list", "uchar", "int"]:
            raise UserError(f"{path}: faces must be 'list uchar int'")
    if nv is None or nf is None or props[:3] != ["x", "y", "z"]:
        raise UserError(f"{path}: no vertex x y z / face elements")
    body = raw[m.end():]
    vbytes = nv * 4 * len(props)
    if len(body) < vbytes + nf * 13:
        raise UserError(f"{path}: truncated mesh")
    vert = np.frombuffer(body, "<f4", nv * len(props)).reshape(nv, len(props))[:, :3]
    face = np.frombuffer(body, dtype=[("n", "u1"), ("i", "<i4", (3,))], count=nf,
                         offset=vbytes)
    if nf and not (face["n"] == 3).all():
        raise UserError(f"{path}: only triangles are supported")
    return vert.astype(np.float32), face["i"].astype(np.int64)


def write_obj(path: Path, vertices: np.ndarray, triangles: np.ndarray,
              normals: np.ndarray | None = None, comments: tuple[str, ...] = ()) -> None:
    """Write a mesh as Wavefront OBJ (vertices, optional per-vertex normals, triangles)."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    t = np.asarray(triangles, np.int64).reshape(-1, 3) + 1
    buf = io.StringIO()
    for c in comments:
        buf.write(f"# {c}\n")
    np.savetxt(buf, v, fmt="v %.6f %.6f %.6f")
    if normals is not None:
        np.savetxt(buf, np.asarray(normals, np.float64).reshape(-1, 3), fmt="vn %.6f %.6f %.6f")
        np.savetxt(buf, np.repeat(t, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
    else:
        np.savetxt(buf, t, fmt="f %d %d %d")
    atomic_write_bytes(Path(path), buf.getvalue().encode("ascii"))
