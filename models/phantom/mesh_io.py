"""Mesh files of phantoms: OBJ text out (with vertex normals, byte-identical per mesh) and OBJ/PLY in.

:func:`write_obj` / :func:`obj_text` write what :class:`lapclip.models.phantom.mesh.TriMesh` holds (metres,
frame P, 6 decimals); :func:`read_mesh` reads a user's OBJ or PLY (ASCII or binary; polygons
fan-triangulated) and raises :class:`lapclip.models.phantom.mesh.MeshError` with one line naming the file.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

from lapclip.models.phantom.mesh import DECIMALS, MeshError, TriMesh


def obj_text(mesh: TriMesh) -> str:
    """Wavefront OBJ text with vertex normals (``f a//a b//b c//c``, 1-based), 6 decimals."""
    v = np.round(mesh.vertices, DECIMALS) + 0.0  # + 0.0 turns -0.0 into 0.0
    n = np.round(mesh.vertex_normals, DECIMALS) + 0.0
    f = mesh.faces + 1
    parts = [f"# lapclip phantom mesh '{mesh.name}', metres, frame P\n",
             ("v %.6f %.6f %.6f\n" * len(v)) % tuple(v.ravel().tolist()),
             ("vn %.6f %.6f %.6f\n" * len(n)) % tuple(n.ravel().tolist()),
             ("f %d//%d %d//%d %d//%d\n" * len(f)) % tuple(np.repeat(f, 2, axis=1).ravel().tolist())]
    return "".join(parts)


def write_obj(mesh: TriMesh, path: Path) -> None:
    """Write the mesh as OBJ text and remember the file in ``mesh.source``."""
    Path(path).write_text(obj_text(mesh))
    mesh.source = Path(path)


def read_obj(path: Path) -> TriMesh:
    """Read the vertices and faces of an OBJ file (polygons are fan-triangulated; other records are
    ignored)."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise MeshError(f"{path}: cannot read OBJ ({e})") from None
    lines = text.splitlines()
    v_lines = [ln for ln in lines if ln.startswith("v ")]
    f_lines = [ln for ln in lines if ln.startswith("f ")]
    try:
        flat = " ".join(ln[2:] for ln in v_lines).split()
        if len(flat) == 3 * len(v_lines):
            verts = np.array(flat, float).reshape(-1, 3)
        else:  # vertex colours or weights after x y z
            rows = [ln.split()[1:4] for ln in v_lines]
            if any(len(r) != 3 for r in rows):
                raise ValueError
            verts = np.array(rows, float).reshape(-1, 3)
    except ValueError:
        raise MeshError(f"{path}: bad vertex line (expected 'v x y z')") from None
    # Fast path: all faces are triangles ("f a b c", "f a//n ...", "f a/t/n ...").
    tokens = re.sub(r"/\S*", "", "\n".join(f_lines)).split()
    if len(tokens) == 4 * len(f_lines) and all(t == "f" for t in tokens[::4]):
        try:
            idx = np.array(tokens, dtype=object).reshape(-1, 4)[:, 1:].astype(np.int64)
        except ValueError:
            raise MeshError(f"{path}: bad face line (expected 'f a b c')") from None
        idx = np.where(idx > 0, idx - 1, len(verts) + idx)
        return TriMesh(verts, idx, path.stem)
    faces = []
    try:
        for ln in f_lines:
            idx = [int(tok.partition("/")[0]) for tok in ln.split()[1:]]
            if len(idx) < 3:
                raise MeshError(f"{path}: face with fewer than 3 vertices ({ln.strip()!r})")
            idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
            faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    except ValueError:
        raise MeshError(f"{path}: bad face line (expected 'f a b c')") from None
    return TriMesh(verts, np.array(faces, np.int64).reshape(-1, 3), path.stem)


_PLY_TYPES = {"char": "b", "int8": "b", "uchar": "B", "uint8": "B", "short": "h", "int16": "h",
              "ushort": "H", "uint16": "H", "int": "i", "int32": "i", "uint": "I", "uint32": "I",
              "float": "f", "float32": "f", "double": "d", "float64": "d"}


def read_ply(path: Path) -> TriMesh:
    """Read vertices (x, y, z) and faces of an ASCII or binary PLY file."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise MeshError(f"{path}: cannot read PLY ({e})") from None
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise MeshError(f"{path}: not a PLY file (no 'ply' header)")
    body_start = data.index(b"\n", end) + 1
    header = data[:end].decode("ascii", "replace").splitlines()
    fmt, elements = None, []
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append([tok[1], int(tok[2]), []])
        elif tok[0] == "property" and elements:
            if tok[1] == "list":
                elements[-1][2].append((tok[4], "list", tok[2], tok[3]))
            else:
                elements[-1][2].append((tok[2], tok[1]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshError(f"{path}: unsupported PLY format {fmt!r}")
    verts, faces = np.zeros((0, 3)), []
    try:
        if fmt == "ascii":
            lines = data[body_start:].decode("ascii").split("\n")
            pos = 0
            for name, count, props in elements:
                rows = lines[pos:pos + count]
                pos += count
                if name == "vertex":
                    names = [p[0] for p in props]
                    arr = np.array([r.split()[:len(props)] for r in rows], float).reshape(count, -1)
                    verts = arr[:, [names.index("x"), names.index("y"), names.index("z")]]
                elif name == "face":
                    for r in rows:
                        vals = [int(float(x)) for x in r.split()]
                        faces.append(vals[1:1 + vals[0]])
        else:
            order = "<" if fmt == "binary_little_endian" else ">"
            off = body_start
            for name, count, props in elements:
                if all(len(p) == 2 for p in props):
                    dt = np.dtype([(p[0], order + _PLY_TYPES[p[1]]) for p in props])
                    arr = np.frombuffer(data, dt, count, off)
                    off += dt.itemsize * count
                    if name == "vertex":
                        verts = np.stack([arr["x"], arr["y"], arr["z"]], 1).astype(float)
                    continue
                for _ in range(count):
                    row = []
                    for p in props:
                        if len(p) == 2:
                            c = order + _PLY_TYPES[p[1]]
                            row.append(struct.unpack_from(c, data, off)[0])
                            off += struct.calcsize(c)
                        else:
                            cc, ci = order + _PLY_TYPES[p[2]], _PLY_TYPES[p[3]]
                            n = struct.unpack_from(cc, data, off)[0]
                            off += struct.calcsize(cc)
                            vals = struct.unpack_from(order + ci * n, data, off)
                            off += struct.calcsize(order + ci * n)
                            if name == "face":
                                faces.append(list(vals))
    except (ValueError, KeyError, IndexError, struct.error) as e:
        raise MeshError(f"{path}: malformed PLY body ({e})") from None
    tris = [[fc[0], fc[k], fc[k + 1]] for fc in faces for k in range(1, len(fc) - 1)]
    return TriMesh(np.asarray(verts, float).reshape(-1, 3), np.array(tris, np.int64).reshape(-1, 3),
                   path.stem)


def read_mesh(path: Path) -> TriMesh:
    """Read an .obj or .ply mesh."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: mesh file not found")
    suffix = path.suffix.lower()
    if suffix in (".obj", ".ply"):
        mesh = read_obj(path) if suffix == ".obj" else read_ply(path)
        mesh.source = path
        return mesh
    raise MeshError(f"{path}: unsupported mesh format {suffix!r} (use .obj or .ply)")
