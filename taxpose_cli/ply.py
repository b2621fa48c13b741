"""PLY point clouds with numpy alone: the vertex element of ASCII and binary PLY files.

Reads what open3d, trimesh, PCL, MeshLab and depth-camera tools write: ``format ascii``,
``binary_little_endian`` or ``binary_big_endian``; the vertex element's ``x y z`` (any numeric type)
and optional ``red green blue`` (uchar 0..255 or float 0..1); other vertex properties are skipped, and
so are other elements (faces, edges) that come after the vertices. Writes binary little-endian, double
``x y z`` and uchar colours, as open3d does. Problems raise ``ValueError`` with a one-line message;
:mod:`taxpose_cli.cloud_io` adds the file's name.
"""

from __future__ import annotations

import numpy as np

_TYPES = {  # PLY scalar type names (both spellings) -> numpy type characters
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_ENDIAN = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "="}
_HEADER_LIMIT = 64 * 1024  # a header longer than this is not a PLY header


def _parse_header(data: bytes) -> tuple[str, list[tuple[str, int, list]], int]:
    """(format, [(element name, count, [(property, type or None for lists)])], body offset)."""
    if not data.startswith(b"ply"):
        raise ValueError("not a PLY file (no 'ply' magic line)")
    end = data.find(b"end_header", 0, _HEADER_LIMIT)
    if end < 0:
        raise ValueError("no 'end_header' line")
    body = data.index(b"\n", end) + 1 if b"\n" in data[end:end + 64] else len(data)
    fmt, elements = None, []
    for raw in data[:end].decode("ascii", errors="replace").splitlines()[1:]:
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if len(words) < 2 or words[1] not in _ENDIAN:
                raise ValueError(f"unknown PLY format line '{raw.strip()}'")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise ValueError(f"bad element line '{raw.strip()}'")
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise ValueError("a property before any element")
            if len(words) == 5 and words[1] == "list":
                elements[-1][2].append((words[4], None))
            elif len(words) == 3 and words[1] in _TYPES:
                elements[-1][2].append((words[2], _TYPES[words[1]]))
            else:
                raise ValueError(f"bad property line '{raw.strip()}'")
    if fmt is None:
        raise ValueError("no format line")
    return fmt, elements, body


def read_ply(data: bytes) -> tuple[np.ndarray, np.ndarray | None]:
    """Points (K, 3) float64 and colours (K, 3) float64 in [0, 1] or None, from a PLY file's bytes."""
    fmt, elements, offset = _parse_header(data)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise ValueError("no vertex element")
    before = elements[: names.index("vertex")]
    _, count, props = elements[names.index("vertex")]
    if any(t is None for t in props):
        raise ValueError("list properties in the vertex element are not supported")
    prop_names = [p for p, _ in props]
    if not {"x", "y", "z"} <= set(prop_names):
        raise ValueError("the vertex element has no x, y, z properties")
    if count == 0:
        return np.zeros((0, 3)), None
    if fmt == "ascii":
        lines = data[offset:].decode("ascii", errors="replace").splitlines()
        skip = sum(c for _, c, _ in before)
        rows = [ln for ln in lines[skip:] if ln.strip()][:count]
        if len(rows) < count:
            raise ValueError(f"the header promises {count} vertices, the file has {len(rows)}")
        try:
            table = np.array([r.split()[: len(props)] for r in rows], dtype=np.float64)
        except ValueError:
            raise ValueError("a vertex line is not all numbers") from None
        if table.ndim != 2 or table.shape[1] != len(props):
            raise ValueError(f"vertex lines need {len(props)} values each")
        column = {p: table[:, i] for i, p in enumerate(prop_names)}
    else:
        if any(t is None for e in before for _, t in e[2]):
            raise ValueError("list-valued elements before the vertices are not supported")
        end = _ENDIAN[fmt]
        offset += sum(c * sum(np.dtype(t).itemsize for _, t in p) for _, c, p in before)
        dtype = np.dtype([(p, end + t) for p, t in props])
        if len(data) < offset + count * dtype.itemsize:
            raise ValueError(f"the file ends before its {count} vertices")
        table = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
        column = {p: table[p] for p in prop_names}
    points = np.stack([column["x"], column["y"], column["z"]], axis=1).astype(np.float64)  # (K, 3)
    colors = None
    if {"red", "green", "blue"} <= set(prop_names):
        rgb = np.stack([column["red"], column["green"], column["blue"]], axis=1)
        kinds = {dict(props)[c] for c in ("red", "green", "blue")}
        colors = rgb.astype(np.float64) / (255.0 if kinds <= {"u1"} else 1.0)  # (K, 3)
    return points, colors


def ply_bytes(points: np.ndarray, colors: np.ndarray | None = None) -> bytes:
    """A binary little-endian PLY: double x y z, and uchar red green blue when colours (in [0, 1]) are given."""
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    table = np.empty(len(points), dtype=fields)
    table["x"], table["y"], table["z"] = points[:, 0], points[:, 1], points[:, 2]
    if colors is not None:
        rgb = np.clip(np.round(colors * 255.0), 0, 255).astype(np.uint8)
        table["red"], table["green"], table["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    header = ["ply", "format binary_little_endian 1.0", "comment written by taxpose", f"element vertex {len(points)}"]
    header += [f"property {'double' if t == '<f8' else 'uchar'} {n}" for n, t in fields]
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + table.tobytes()
