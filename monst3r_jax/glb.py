"""A minimal glTF 2.0 binary (.glb) writer: coloured point clouds and vertex-coloured triangle meshes.

Why our own: the scene file is written at the end of every run, and importing trimesh (with the scipy
modules it pulls in) cost ~0.5 s of CPU in each process, more than writing the file. glTF needs only a JSON
header and one binary buffer (Khronos glTF 2.0 spec): every point set / mesh becomes one mesh with one
primitive and one node, positions float32 (with the min / max the spec requires), colours as normalised
RGBA uint8 (a vertex attribute element must be 4-byte aligned, so RGB is padded to RGBA), indices uint32.
Any transform is baked into the positions (identity node matrices).
"""

from __future__ import annotations

import json
import os
import pathlib
import struct

import numpy as np

from monst3r_jax.atomic import atomic_path

_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_FLOAT, _UBYTE, _UINT = 5126, 5121, 5125
_POINTS, _TRIANGLES = 0, 4


def _rgba(colors: np.ndarray, n: int, what: str) -> np.ndarray:
    c = np.asarray(colors)
    if c.ndim == 1:  # one colour for every vertex
        c = np.broadcast_to(c, (n, c.shape[0]))
    if c.shape not in ((n, 3), (n, 4)):
        raise ValueError(f"glb: {what} colours must be (3,), (4,), ({n}, 3) or ({n}, 4), got {c.shape}")
    if c.dtype != np.uint8:
        raise ValueError(f"glb: {what} colours must be uint8, got {c.dtype}")
    if c.shape[1] == 3:
        c = np.concatenate([c, np.full((n, 1), 255, np.uint8)], 1)
    return np.ascontiguousarray(c)


def write_glb(path: str | os.PathLike, points=(), meshes=(), generator: str = "monst3r-jax") -> pathlib.Path:
    """Write ``points`` [(xyz (P, 3), colours)] and ``meshes`` [(vertices (V, 3), faces (F, 3) int, colours)]
    to ``path`` atomically. Colours: uint8 RGB or RGBA, per vertex or one for all."""
    blob = bytearray()
    views, accessors, gmeshes = [], [], []

    def add(arr: np.ndarray, target: int, ctype: int, kind: str, normalized: bool = False, bounds: bool = False):
        while len(blob) % 4:
            blob.append(0)
        data = np.ascontiguousarray(arr).tobytes()
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data), "target": target})
        blob.extend(data)
        acc = {"bufferView": len(views) - 1, "componentType": ctype, "count": int(arr.shape[0]), "type": kind}
        if normalized:
            acc["normalized"] = True
        if bounds:
            acc["min"] = [float(v) for v in arr.min(0)]
            acc["max"] = [float(v) for v in arr.max(0)]
        accessors.append(acc)
        return len(accessors) - 1

    def positions(xyz, what):
        xyz = np.asarray(xyz, np.float32)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) == 0:
            raise ValueError(f"glb: {what} positions must be a non-empty (n, 3) array, got {xyz.shape}")
        if not np.isfinite(xyz).all():
            raise ValueError(f"glb: {what} positions contain non-finite values")
        return xyz

    for k, (xyz, colors) in enumerate(points):
        xyz = positions(xyz, f"point set {k}")
        attrs = {"POSITION": add(xyz, _ARRAY_BUFFER, _FLOAT, "VEC3", bounds=True),
                 "COLOR_0": add(_rgba(colors, len(xyz), f"point set {k}"), _ARRAY_BUFFER, _UBYTE, "VEC4", True)}
        gmeshes.append({"name": f"points_{k}", "primitives": [{"attributes": attrs, "mode": _POINTS}]})
    for k, (verts, faces, colors) in enumerate(meshes):
        verts = positions(verts, f"mesh {k}")
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.size == 0:
            raise ValueError(f"glb: mesh {k} faces must be a non-empty (F, 3) array, got {faces.shape}")
        if faces.min() < 0 or faces.max() >= len(verts):
            raise ValueError(f"glb: mesh {k} faces index vertices outside 0..{len(verts) - 1}")
        attrs = {"POSITION": add(verts, _ARRAY_BUFFER, _FLOAT, "VEC3", bounds=True),
                 "COLOR_0": add(_rgba(colors, len(verts), f"mesh {k}"), _ARRAY_BUFFER, _UBYTE, "VEC4", True)}
        idx = add(faces.astype(np.uint32).reshape(-1), _ELEMENT_ARRAY_BUFFER, _UINT, "SCALAR")
        gmeshes.append({"name": f"mesh_{k}", "primitives": [{"attributes": attrs, "indices": idx,
                                                             "mode": _TRIANGLES}]})
    if not gmeshes:
        raise ValueError("glb: nothing to write (no points and no meshes)")
    while len(blob) % 4:
        blob.append(0)
    doc = {"asset": {"version": "2.0", "generator": generator}, "scene": 0,
           "scenes": [{"nodes": list(range(len(gmeshes)))}],
           "nodes": [{"mesh": i} for i in range(len(gmeshes))], "meshes": gmeshes,
           "accessors": accessors, "bufferViews": views, "buffers": [{"byteLength": len(blob)}]}
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)  # the JSON chunk is padded with spaces
    total = 12 + 8 + len(js) + 8 + len(blob)
    path = pathlib.Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(struct.pack("<4sII", b"glTF", 2, total))
            f.write(struct.pack("<I4s", len(js), b"JSON"))
            f.write(js)
            f.write(struct.pack("<I4s", len(blob), b"BIN\0"))
            f.write(blob)
    return path


def read_glb(path: str | os.PathLike) -> list[dict]:
    """The meshes of a .glb written by `write_glb` (or any glb whose primitives use only the attributes and
    types above, node transforms ignored): [{'name', 'mode', 'POSITION', 'COLOR_0', 'indices' (or None)}]."""
    raw = pathlib.Path(path).read_bytes()
    magic, version, total = struct.unpack_from("<4sII", raw, 0)
    if magic != b"glTF" or version != 2 or total != len(raw):
        raise ValueError(f"{path}: not a glTF 2.0 binary file (magic {magic!r}, version {version}, "
                         f"length {total} vs {len(raw)})")
    jlen, jtype = struct.unpack_from("<I4s", raw, 12)
    doc = json.loads(raw[20:20 + jlen])
    blen, _ = struct.unpack_from("<I4s", raw, 20 + jlen)
    blob = memoryview(raw)[28 + jlen:28 + jlen + blen]
    dtypes = {_FLOAT: np.float32, _UBYTE: np.uint8, _UINT: np.uint32}
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}

    def accessor(i):
        a = doc["accessors"][i]
        v = doc["bufferViews"][a["bufferView"]]
        arr = np.frombuffer(blob, dtypes[a["componentType"]], a["count"] * width[a["type"]], v["byteOffset"])
        return arr.reshape(a["count"], -1) if a["type"] != "SCALAR" else arr

    out = []
    for m in doc["meshes"]:
        for p in m["primitives"]:
            out.append({"name": m.get("name"), "mode": p.get("mode", _TRIANGLES),
                        **{k: accessor(i) for k, i in p["attributes"].items()},
                        "indices": accessor(p["indices"]).reshape(-1, 3) if "indices" in p else None})
    return out
