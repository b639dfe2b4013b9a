"""Vertex and face counts of a mesh file from its headers or record prefixes, before anything
is parsed or allocated (`count_elements`; ingest checks them against IngestLimits)."""
from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np

from tetrapipe.pipeline.obj import ObjSyntaxError, decode_text


def _count_records(buf, key: str) -> int:
    """Lines of `buf` (bytes or str) starting with `key` then a blank: a cheap lower bound on
    the records the parser will read (no allocation; leading blanks are not counted)."""
    if isinstance(buf, bytes):
        k = key.encode()
        nl, sp, tab = b"\n", b" ", b"\t"
    else:
        k, nl, sp, tab = key, "\n", " ", "\t"
    n = buf.count(nl + k + sp) + buf.count(nl + k + tab)
    return n + (buf.startswith(k + sp) or buf.startswith(k + tab))


_WS = np.zeros(256, bool)
_WS[[9, 10, 11, 12, 13, 32]] = True


_COUNT_CHUNK = 1 << 20


def _record_tokens(buf, key: str | None, skip: int = 1) -> np.ndarray:
    """(see `_record_chunks`) the counts of every such line, as one array."""
    parts = list(_record_chunks(buf, key, skip))
    return np.concatenate(parts) if parts else np.zeros(0, np.int64)


def _record_triangles(buf, key: str, skip: int = 1) -> int:
    """sum(max(k - 2, 0)) over `_record_chunks`' counts k, chunk by chunk (no per-line array
    for the whole file: 6M triangle lines stay within the file's bytes plus a few MB)."""
    return sum(_polygon_triangles(c) for c in _record_chunks(buf, key, skip))


def _record_chunks(buf, key: str | None, skip: int = 1):
    """Whitespace-separated tokens on each line of `buf` that starts with `key` and a blank
    (as `_count_records` counts them), less `skip`, one int64 per such line in order.

    Streams `buf` in 4 MiB chunks through numpy (a few tens of MB whatever the file; a
    line may span chunks: its count carries over), so a 12 MB `f` line of 6M corners costs
    what its bytes do, not the 128 B per corner the parser's arrays would."""
    if isinstance(buf, str):
        buf = buf.encode("utf-8", "surrogatepass")
    if key is None:                       # every non-blank line
        for c in _line_chunks(buf):
            yield c - skip
        return
    k = key.encode()
    data = np.frombuffer(buf, np.uint8)
    carry_tok, carry_rec, prev_ws = 0, False, True
    at_line_start = True
    for lo in range(0, len(data), _COUNT_CHUNK):
        a = data[lo:lo + _COUNT_CHUNK]
        ws = _WS[a]
        starts_tok = ~ws
        starts_tok[1:] &= ws[:-1]
        starts_tok[0] &= prev_ws
        nl = np.flatnonzero(a == 10)
        # line j of this chunk spans (nl[j-1], nl[j]]; line 0 continues the carried line
        line_start = np.concatenate(([0], nl + 1))
        is_rec = np.zeros(len(line_start), bool)
        for_rec = line_start[1:]                       # complete line starts in this chunk
        okpos = for_rec + len(k) < len(a)
        cand = for_rec[okpos]
        hit = np.ones(len(cand), bool)
        for i, ch in enumerate(k):
            hit &= a[cand + i] == ch
        nxt = a[cand + len(k)]
        hit &= (nxt == 32) | (nxt == 9)
        is_rec[1:][okpos] = hit
        # a line start this close to the chunk end: decided from the raw bytes
        for j in np.flatnonzero(~okpos):
            pos = lo + int(for_rec[j])
            is_rec[1 + j] = bytes(buf[pos:pos + len(k) + 1]) in (k + b" ", k + b"\t")
        if lo == 0:
            is_rec[0] = bytes(buf[:len(k) + 1]) in (k + b" ", k + b"\t")
        else:
            is_rec[0] = carry_rec
        cs = np.cumsum(starts_tok, dtype=np.int32)
        ends = np.concatenate((cs[nl], cs[-1:]))         # tokens up to each line's end
        per_line = np.diff(ends, prepend=0)
        per_line[0] += carry_tok if not at_line_start or lo else 0
        done = per_line[:-1][is_rec[:-1]]             # lines ended by a newline here
        if len(nl):
            yield done.astype(np.int64) - skip
            carry_tok, carry_rec = int(per_line[-1]), bool(is_rec[-1])
        else:                                          # no newline: the line goes on
            carry_tok, carry_rec = int(per_line[0]), bool(is_rec[0])
        prev_ws = bool(ws[-1])
        at_line_start = False
    if carry_rec:
        yield np.array([carry_tok - skip], np.int64)


def _line_chunks(buf: bytes):
    """Tokens per non-blank line of `buf`, one array per 1 MiB chunk (like `_record_chunks`)."""
    data = np.frombuffer(buf, np.uint8)
    carry, prev_ws = 0, True
    for lo in range(0, len(data), _COUNT_CHUNK):
        a = data[lo:lo + _COUNT_CHUNK]
        ws = _WS[a]
        st = ~ws
        st[1:] &= ws[:-1]
        st[0] &= prev_ws
        nl = np.flatnonzero(a == 10)
        cs = np.cumsum(st, dtype=np.int32)
        per_line = np.diff(np.concatenate((cs[nl], cs[-1:])), prepend=0).astype(np.int64)
        per_line[0] += carry
        done = per_line[:-1]
        yield done[done > 0]
        carry, prev_ws = int(per_line[-1]), bool(ws[-1])
    if carry > 0:
        yield np.array([carry], np.int64)


def _polygon_triangles(corners: np.ndarray) -> int:
    """Triangles a fan triangulation makes of polygons of `corners` corners: sum(k - 2)."""
    return int(np.maximum(corners - 2, 0).sum())


_WIDE_BOMS = (b"\xff\xfe", b"\xfe\xff", b"\x00\x00\xfe\xff")


def _text_for_counting(data: bytes):
    """UTF-16/32 text must be decoded before its records can be counted; others are not."""
    if data.startswith(_WIDE_BOMS):
        try:
            return decode_text(data)
        except ObjSyntaxError:
            return data
    return data


def gltf_json(data: bytes, suffix: str) -> dict | None:
    """The JSON of a GLB (first chunk) or glTF file, or None when it does not parse."""
    try:
        if suffix == ".glb":
            if len(data) < 20 or data[:4] != b"glTF":
                return None
            clen, ctype = struct.unpack_from("<II", data, 12)
            if ctype != 0x4E4F534A:  # 'JSON'
                return None
            raw = data[20:20 + clen]
        else:
            raw = data
        tree = json.loads(raw.decode("utf-8-sig"))
    except (ValueError, struct.error, UnicodeDecodeError, RecursionError):
        return None
    return tree if isinstance(tree, dict) else None


def _gltf_counts(tree: dict) -> tuple[int | None, int | None]:
    """(vertices, triangles) a glTF scene instantiates: accessor counts of each mesh times
    the nodes of the default scene that instance it (as trimesh builds the scene graph)."""
    try:
        accessors = tree.get("accessors") or []

        def count(i) -> int:
            c = accessors[i].get("count", 0) if isinstance(i, int) and 0 <= i < len(accessors) \
                else 0
            return c if isinstance(c, int) and c > 0 else 0

        per_mesh = []
        for mesh in tree.get("meshes") or []:
            nv = nf = 0
            for prim in (mesh or {}).get("primitives") or []:
                v = count((prim.get("attributes") or {}).get("POSITION"))
                n = count(prim["indices"]) if "indices" in prim else v
                mode = prim.get("mode", 4)
                nv += v
                nf += n // 3 if mode == 4 else max(n - 2, 0) if mode in (5, 6) else 0
            per_mesh.append((nv, nf))
        nodes = tree.get("nodes") or []
        scenes = tree.get("scenes")
        uses = [0] * len(per_mesh)
        if scenes:
            idx = tree.get("scene", 0)
            idx = idx if isinstance(idx, int) and 0 <= idx < len(scenes) else 0
            stack = list((scenes[idx] or {}).get("nodes") or [])
            seen: set[int] = set()
            while stack:
                n = stack.pop()
                if not isinstance(n, int) or not 0 <= n < len(nodes) or n in seen:
                    continue
                seen.add(n)
                node = nodes[n] or {}
                stack.extend(node.get("children") or [])
                m = node.get("mesh")
                if isinstance(m, int) and 0 <= m < len(uses):
                    uses[m] += 1
        else:  # no scene: every mesh once
            uses = [1] * len(per_mesh)
        return (sum(u * v for u, (v, _) in zip(uses, per_mesh)),
                sum(u * f for u, (_, f) in zip(uses, per_mesh)))
    except (AttributeError, TypeError, KeyError, IndexError, ValueError):
        return None, None


_PLY_SIZES = {b"char": 1, b"uchar": 1, b"int8": 1, b"uint8": 1, b"short": 2, b"ushort": 2,
              b"int16": 2, b"uint16": 2, b"int": 4, b"uint": 4, b"int32": 4, b"uint32": 4,
              b"float": 4, b"float32": 4, b"double": 8, b"float64": 8}


def _ply_counts(data: bytes) -> tuple[int | None, int | None]:
    """(vertices, triangles) from a PLY header's `element` lines; polygons count k - 2 each
    where the file tells k without parsing (`_ply_triangles`), else one each."""
    if not data.startswith(b"ply"):
        return None, None
    end = data.find(b"end_header", 0, 1 << 16)
    nv = nf = None
    elements: list[list] = []          # [name, count, [(kind, types)]]
    fmt = b""
    for line in data[:end if end >= 0 else 1 << 16].splitlines():
        t = line.split()
        if len(t) >= 2 and t[0] == b"format":
            fmt = t[1]
        if len(t) >= 3 and t[0] == b"element":
            try:
                n = int(t[2])
            except ValueError:
                continue
            elements.append([t[1], n, []])
            if t[1] == b"vertex":
                nv = n
            elif t[1] == b"face":
                nf = n
        elif len(t) >= 3 and t[0] == b"property" and elements:
            elements[-1][2].append((b"list", t[2:4]) if t[1] == b"list" else (b"scalar", t[1:2]))
    if nf and end >= 0:
        try:
            tri = _ply_triangles(data, end, fmt, elements)
        except (IndexError, ValueError, KeyError):
            tri = None
        if tri is not None:
            nf = max(nf, tri)
    return nv, nf


def _ply_triangles(data: bytes, end: int, fmt: bytes, elements: list) -> int | None:
    """sum(k - 2) over a PLY's faces, from sizes alone: binary, the face element last with
    one list property (its count and index types) and fixed-size scalars: the face
    section's byte length gives the corner total exactly; ASCII: the tokens on the face
    lines less the count and scalar columns (`_record_tokens`). None when the layout is
    another (then each polygon counts as one face, as before)."""
    body = data.find(b"\n", end) + 1
    if body <= 0 or not elements or elements[-1][0] != b"face":
        return None
    name, nf, props = elements[-1]
    lists = [p for p in props if p[0] == b"list"]
    if len(lists) != 1 or nf <= 0:
        return None
    scalars = sum(_PLY_SIZES[p[1][0]] for p in props if p[0] == b"scalar")
    if fmt.startswith(b"binary"):
        cnt, idx = (_PLY_SIZES[x] for x in lists[0][1])
        before = 0
        for _n, count, ps in elements[:-1]:
            if any(p[0] == b"list" for p in ps):
                return None                   # variable-size rows before the faces
            before += count * sum(_PLY_SIZES[p[1][0]] for p in ps)
        section = len(data) - body - before
        corners = (section - nf * (cnt + scalars)) // idx
        return max(int(corners) - 2 * nf, 0)
    if fmt == b"ascii":
        skip = sum(c for _n, c, _p in elements[:-1])
        pos = body
        for _ in range(skip):                 # the lines before the faces (no allocation)
            pos = data.find(b"\n", pos) + 1
            if pos <= 0:
                return None
        n_scalar = sum(1 for p in props if p[0] == b"scalar")
        tri, left = 0, nf
        for c in _record_chunks(memoryview(data)[pos:], None, skip=1 + n_scalar):
            tri += _polygon_triangles(c[:left])
            left -= len(c)
            if left <= 0:
                break
        return tri
    return None


def _off_counts(data: bytes) -> tuple[int | None, int | None]:
    """(vertices, polygons) from an OFF header (the first numbers after the keyword)."""
    head = _text_for_counting(data[:4096])
    if isinstance(head, bytes):
        head = head.decode("latin-1")
    toks = re.sub(r"#[^\n]*", " ", head).split()
    if len(toks) < 3 or not re.match(r"^(ST)?(C)?(N)?(4)?(n)?OFF$", toks[0]):
        return None, None
    try:
        return int(toks[1]), int(toks[2])
    except ValueError:
        return None, None


def _stl_counts(data: bytes) -> tuple[int | None, int | None]:
    if len(data) >= 84:
        n = int.from_bytes(data[80:84], "little")
        if len(data) == 84 + 50 * n:
            return 3 * n, n
    if data[:512].lstrip().lower().startswith(b"solid"):
        n = data.count(b"endfacet") + data.count(b"ENDFACET")
        return 3 * n, n
    return None, None


def count_elements(path: Path, data: bytes, suffix: str,
                   gltf: dict | None = None) -> tuple[int | None, int | None]:
    """(vertices, faces) a mesh file holds, counted from its headers or record prefixes before
    anything is parsed or allocated (None: unknown). Lower bounds of what the readers build
    (OBJ: `v` / `f` records; PLY, OFF: header counts, polygons as one face each; STL: header
    or facets; glTF/GLB: accessor counts summed over the scene's node instances; `gltf`: its
    JSON when already parsed)."""
    if suffix == ".obj":
        buf = _text_for_counting(data)
        nf = _count_records(buf, "f")
        if nf:       # a polygon of k corners is k - 2 triangles (issue 27, item 3)
            nf = max(nf, _record_triangles(buf, "f"))
        return _count_records(buf, "v"), nf
    if suffix == ".ply":
        return _ply_counts(data)
    if suffix == ".off":
        nv, nf = _off_counts(data)
        if nf:      # polygons: a line of T > 12 tokens (more than any vertex line has) is a
            # face of k >= T - 5 corners (at most 4 colour values follow), so >= T - 7 triangles
            big = sum(int((t[t > 12] - 7).sum())
                      for t in _record_chunks(_text_for_counting(data), None, skip=0))
            nf = max(nf, big)
        return nv, nf
    if suffix == ".stl":
        return _stl_counts(data)
    if suffix in (".glb", ".gltf"):
        tree = gltf if gltf is not None else gltf_json(data, suffix)
        return _gltf_counts(tree) if tree is not None else (None, None)
    return None, None
