"""Text mesh formats -> arrays: Wavefront OBJ + MTL, and OFF (vectorised; no file-system
access or policy here).

The OBJ parser reads the records a ground-truth dataset needs: `v` (optionally with r g b),
`vt`, `f` (any `v`, `v/vt`, `v//vn`, `v/vt/vn` corner form, polygons fan-triangulated,
positive or negative (relative) indices), `usemtl`, `mtllib`, and counts `l` / `p` records.
One regex pass classifies the records; numbers are parsed in bulk with numpy, so the cost is a
few C-level passes over the text rather than a Python loop per vertex or face.

Malformed content raises `ObjSyntaxError` (a ValueError); the caller names the file.
Messages never quote the file's bytes: they give a record number or byte offset and what
was expected (a file may be anything a symlink points at).

Why hand-written rather than trimesh's OBJ loader (trimesh.exchange.obj.load_obj, 5.x):
- materials: it reads the first `mtllib` record only (`text.find("mtllib")`) and takes that
  whole line as one file name; ShapeNet models reference several MTL files (several records,
  or several names on one line), and materials defined in the others would be lost.
  `ObjData.mtllibs` keeps every argument, and tetrapipe.pipeline.ingest resolves each one.
- warnings as data: it reports a missing MTL, an undefined material, out-of-range UV indices
  or faces with fewer than 3 corners only through `log.debug`, so nothing reaches the caller;
  here they are `ObjData` counts and `warnings`, which ingest writes into the shape's (and
  the record's) warnings.
The geometry is the same as trimesh's (tests/test_obj_vs_trimesh.py holds the two together
on pymeshlab's sample meshes).
"""
from __future__ import annotations

import codecs
import re
from dataclasses import dataclass, field

import numpy as np


class ObjSyntaxError(ValueError):
    """The text is not a well-formed OBJ / MTL file."""


def quote_ref(name: str, limit: int = 80) -> str:
    """A name or file reference written in a mesh file, quoted for a message: non-printable
    characters escaped, at most `limit` characters."""
    name = str(name)
    short = name if len(name) <= limit else name[:limit] + "..."
    return repr("".join(c if c.isprintable() else "?" for c in short))


# keyword at the start of a line (after blanks), then the body up to a comment or line end
_RECORD = re.compile(r"^[ \t]*(v|vt|f|usemtl|mtllib|l|p)(?=[ \t\r\n]|$)([^\n#]*)", re.M)
_CONTINUATION = re.compile(r"\\\r?\n")
# whitespace bytes the tokeniser treats as separators (str.split() agrees on ASCII)
_SEP = np.zeros(256, dtype=bool)
_SEP[[9, 10, 11, 12, 13, 32]] = True
# an empty field in a face corner: "1//3" -> "1/0/3", "1/" -> "1/0", "/2" -> "0/2"
_EMPTY_AFTER = re.compile(r"(?<=/)(?=/|\s|\Z)")
_EMPTY_BEFORE = re.compile(r"(?:(?<=\s)|^)(?=/)")


def decode_text(data: bytes) -> str:
    """Bytes of a text mesh/material file -> str.

    UTF-8 (BOM optional) and UTF-16/32 with a BOM decode; other bytes fall back to Latin-1
    (ShapeNet material names are not always UTF-8). NUL bytes or many control bytes mean a
    binary file: ObjSyntaxError.
    """
    for bom, codec in ((codecs.BOM_UTF32_LE, "utf-32"), (codecs.BOM_UTF32_BE, "utf-32"),
                       (codecs.BOM_UTF8, "utf-8-sig"), (codecs.BOM_UTF16_LE, "utf-16"),
                       (codecs.BOM_UTF16_BE, "utf-16")):
        if data.startswith(bom):
            try:
                text = data.decode(codec)
            except UnicodeDecodeError as exc:
                raise ObjSyntaxError(f"bad {codec} text at byte {exc.start}") from None
            if "\x00" in text:
                raise ObjSyntaxError(f"NUL characters in {codec} text")
            return text
    raw = np.frombuffer(data, dtype=np.uint8)
    if (raw == 0).any():
        raise ObjSyntaxError("binary data (NUL bytes) in a text file")
    control = (raw < 32) & ~_SEP[raw]
    if len(raw) and control.mean() > 0.05:
        raise ObjSyntaxError("binary data (control bytes) in a text file")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _has_empty_field(text: str) -> bool:
    """Whether a '/' starts or ends a corner token (an empty field the fast path missed)."""
    raw = np.frombuffer(text.encode("utf-8", "surrogatepass"), dtype=np.uint8)
    pad = np.concatenate([[32], raw, [32]])
    at = np.flatnonzero(pad == 47)
    nxt, prv = pad[at + 1], pad[at - 1]
    return bool((_SEP[nxt] | (nxt == 47) | _SEP[prv]).any())


def _tokenise(text: str) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Rows joined by '\\n' -> (tokens, row of each token (T,), token byte starts (T,), bytes)."""
    raw = np.frombuffer(text.encode("utf-8", "surrogatepass"), dtype=np.uint8)
    sep = _SEP[raw]
    is_start = ~sep
    is_start[1:] &= sep[:-1]
    starts = np.flatnonzero(is_start)
    rows = np.searchsorted(np.flatnonzero(raw == 10), starts)  # newlines before each token
    tokens = text.split()
    if len(tokens) != len(starts):
        raise ObjSyntaxError("unexpected (non-ASCII) whitespace inside records")
    return tokens, rows.astype(np.int64), starts, raw


def _first_bad(tokens: list[str], dtype) -> int:
    """Index of the first token numpy cannot convert to dtype (bisection, vectorised)."""
    lo, hi = 0, len(tokens)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        try:
            np.array(tokens[lo:mid], dtype=dtype)
            lo = mid
        except (ValueError, OverflowError):
            hi = mid
    return lo


def _numeric_rows(bodies: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Record bodies (R,) object -> (values (T,) float64, row starts (R,), counts (R,))."""
    tokens, rows, _, _ = _tokenise("\n".join(bodies))
    try:
        values = np.array(tokens, dtype=np.float64)
    except ValueError:
        row = int(rows[_first_bad(tokens, np.float64)]) + 1
        raise ObjSyntaxError(f"bad number in '{what}' record #{row} (not a decimal number)") \
            from None
    counts = np.bincount(rows, minlength=len(bodies)).astype(np.int64)
    return values, np.cumsum(counts) - counts, counts


def fan_triangulate(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Polygons stored back to back, `corners` (P,) each -> triangles as positions into that
    corner list (T, 3) int64 and the polygon of each triangle (T,). Polygons with fewer than 3
    corners yield none. Fans from the first corner (exact for convex polygons)."""
    corners = np.asarray(corners, dtype=np.int64)
    first = np.cumsum(corners) - corners
    ntri = np.maximum(corners - 2, 0)
    tri_row = np.repeat(np.arange(len(corners)), ntri)
    k = np.arange(ntri.sum()) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    base = first[tri_row]
    return np.stack([base, base + k, base + k + 1], axis=1).reshape(-1, 3), tri_row


@dataclass
class ObjData:
    """Parsed OBJ geometry, in file order. Indices are 0-based and already resolved."""

    vertices: np.ndarray              # (V, 3) float64
    vertex_colors: np.ndarray | None  # (V, 3) float64 in [0, 1], from `v x y z r g b`
    uvs: np.ndarray                   # (T, 2) float64
    faces: np.ndarray                 # (F, 3) int64 into vertices (triangulated)
    face_uvs: np.ndarray              # (F, 3) int64 into uvs, -1 where a corner has none
    face_groups: np.ndarray           # (F,) int64 into material_names, -1 before any usemtl
    material_names: list[str]
    mtllibs: list[str]                # mtllib arguments as written
    n_polygons: int = 0               # `f` records read
    n_short: int = 0                  # `f` records with fewer than 3 corners (dropped)
    n_bad_uv: int = 0                 # corners whose vt index was out of range (no UV)
    n_lines: int = 0                  # `l` records
    n_points: int = 0                 # `p` records
    warnings: list[str] = field(default_factory=list)


def parse_obj(text: str) -> ObjData:
    """OBJ text -> ObjData. Raises ObjSyntaxError for malformed numbers or face indices."""
    keys, bodies = _records(text)
    is_v, is_vt, is_f = keys == "v", keys == "vt", keys == "f"
    warnings: list[str] = []
    vertices, vertex_colors = _vertices(bodies[is_v], warnings)
    uvs = _uvs(bodies[is_vt])
    rec_f = np.flatnonzero(is_f)
    vi, ti, rows = _face_corners("\n".join(bodies[is_f]))

    n_v, n_t = len(vertices), len(uvs)
    nv_before = np.cumsum(is_v)[rec_f] if len(rec_f) else np.zeros(0, np.int64)
    nt_before = np.cumsum(is_vt)[rec_f] if len(rec_f) else np.zeros(0, np.int64)
    vrow = nv_before[rows] if len(rows) else np.zeros(0, np.int64)
    trow = nt_before[rows] if len(rows) else np.zeros(0, np.int64)
    # positive: 1-based into the whole list; negative: relative to the records read so far
    vres = np.where(vi > 0, vi - 1, vrow + vi)
    if ((vi == 0) | (vres < 0) | (vres >= n_v)).any():
        bad = int(vi[(vi == 0) | (vres < 0) | (vres >= n_v)][0])
        raise ObjSyntaxError(f"face index {bad} out of range ({n_v} vertices)")
    tres = np.where(ti > 0, ti - 1, trow + ti)
    tbad = (ti != 0) & ((tres < 0) | (tres >= n_t))
    tres = np.where((ti == 0) | tbad, -1, tres)

    corners = np.bincount(rows, minlength=len(rec_f)).astype(np.int64)
    corner_ids, tri_row = fan_triangulate(corners)
    faces = vres[corner_ids] if len(corner_ids) else np.zeros((0, 3), np.int64)
    face_uvs = tres[corner_ids] if len(corner_ids) else np.zeros((0, 3), np.int64)
    names, poly_group = _material_groups(keys, bodies, rec_f)
    face_groups = poly_group[tri_row] if len(tri_row) else np.zeros(0, np.int64)

    return ObjData(
        vertices=vertices.reshape(-1, 3),
        vertex_colors=vertex_colors,
        uvs=uvs.reshape(-1, 2),
        faces=faces.astype(np.int64).reshape(-1, 3),
        face_uvs=face_uvs.astype(np.int64).reshape(-1, 3),
        face_groups=face_groups.astype(np.int64),
        material_names=names,
        mtllibs=[b.strip() for b in bodies[keys == "mtllib"] if b.strip()],
        n_polygons=len(rec_f),
        n_short=int((corners < 3).sum()),
        n_bad_uv=int(tbad.sum()),
        n_lines=int((keys == "l").sum()),
        n_points=int((keys == "p").sum()),
        warnings=warnings,
    )


def _records(text: str) -> tuple[np.ndarray, np.ndarray]:
    """OBJ text -> (record keywords (R,) <U6, record bodies (R,) object), in file order."""
    if "\\\n" in text or "\\\r\n" in text:  # a trailing backslash continues the line
        text = _CONTINUATION.sub(" ", text)
    found = _RECORD.findall(text)
    if found:
        keys_t, bodies_t = zip(*found)
    else:
        keys_t, bodies_t = (), ()
    keys = np.array(keys_t, dtype="<U6")
    bodies = np.empty(len(bodies_t), dtype=object)
    bodies[:] = bodies_t
    return keys, bodies


def _vertices(bodies: np.ndarray, warnings: list[str]) -> tuple[np.ndarray, np.ndarray | None]:
    """`v` bodies -> (positions (V, 3) float64, colours (V, 3) in [0, 1] or None)."""
    values, start, counts = _numeric_rows(bodies, "v")
    if (counts < 3).any():
        raise ObjSyntaxError("a 'v' record has fewer than 3 coordinates")
    vertices = values[start[:, None] + np.arange(3)]
    vertex_colors = None
    if len(counts) and (counts >= 6).all():
        rgb = values[start[:, None] + np.arange(3, 6)]
        if np.isfinite(rgb).all():
            if rgb.max(initial=0.0) > 1.0:  # some exporters write 0..255
                rgb = rgb / 255.0
            vertex_colors = np.clip(rgb, 0.0, 1.0)
    elif (counts >= 6).any():
        warnings.append("some 'v' records carry colours and some do not: colours ignored")
    return vertices, vertex_colors


def _uvs(bodies: np.ndarray) -> np.ndarray:
    """`vt` bodies -> (T, 2) float64 (v = 0 when a record has u only)."""
    values, start, counts = _numeric_rows(bodies, "vt")
    if (counts < 1).any():
        raise ObjSyntaxError("a 'vt' record has no coordinates")
    second = np.where(counts >= 2, start + 1, start)
    return np.stack([values[start], np.where(counts >= 2, values[second], 0.0)], axis=1) \
        if len(counts) else np.zeros((0, 2))


def _face_corners(ftext: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`f` bodies joined by '\\n' -> (vertex index, texture index (0: none), face record) per
    corner, (C,) int64 each, indices as written (1-based or negative)."""
    if "/" in ftext:
        ftext = ftext.replace("//", "/0/")  # the common v//vn form, without a regex pass
        if _has_empty_field(ftext):
            ftext = _EMPTY_BEFORE.sub("0", _EMPTY_AFTER.sub("0", ftext))
    tokens, rows, tstart, raw = _tokenise(ftext)
    slash_pos = np.flatnonzero(raw == 47)
    slash_tok = np.searchsorted(tstart, slash_pos, side="right") - 1
    fields = np.bincount(slash_tok, minlength=len(tokens)) + 1 if len(tokens) else \
        np.zeros(0, np.int64)
    if (fields > 3).any():
        raise ObjSyntaxError("a face corner has more than three '/'-separated fields")
    try:
        nums = np.array(ftext.replace("/", " ").split(), dtype=np.int64)
    except (ValueError, OverflowError):
        bad = _first_bad(ftext.replace("/", " ").split(), np.int64)
        tok = int(np.searchsorted(np.cumsum(fields), bad, side="right"))
        row = int(rows[min(tok, len(rows) - 1)]) + 1 if len(rows) else 1
        raise ObjSyntaxError(f"bad index in 'f' record #{row} (not an integer)") from None
    if len(nums) != fields.sum():
        raise ObjSyntaxError("malformed face corner")
    off = np.cumsum(fields) - fields
    vi = nums[off] if len(off) else np.zeros(0, np.int64)
    ti = np.where(fields >= 2, nums[np.minimum(off + 1, max(len(nums) - 1, 0))], 0) \
        if len(off) else np.zeros(0, np.int64)
    return vi, ti, rows


def _material_groups(keys: np.ndarray, bodies: np.ndarray, rec_f: np.ndarray
                     ) -> tuple[list[str], np.ndarray]:
    """(material names in first-use order, group of each face record (P,), -1 before any
    usemtl): the last usemtl record before each face record."""
    rec_m = np.flatnonzero(keys == "usemtl")
    names: list[str] = []
    gid_of: dict[str, int] = {}
    rec_gid = np.empty(len(rec_m), dtype=np.int64)
    for i, body in enumerate(bodies[rec_m]):  # one per usemtl record, not per face
        name = body.strip()
        if name not in gid_of:
            gid_of[name] = len(names)
            names.append(name)
        rec_gid[i] = gid_of[name]
    last = np.searchsorted(rec_m, rec_f) - 1
    return names, np.where(last >= 0, rec_gid[np.maximum(last, 0)] if len(rec_m) else -1, -1)


# ---------------------------------------------------------------- MTL

#: texture-map options and how many arguments each takes (-o/-s/-t take 1 to 3 numbers)
_MAP_OPTIONS = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1,
                "-imfchan": 1, "-mm": 2, "-texres": 1, "-type": 1, "-o": 3, "-s": 3, "-t": 3}


@dataclass
class MtlMaterial:
    """One `newmtl` block; texture references are kept as written (resolved by the caller)."""

    name: str
    kd: tuple[float, float, float] | None = None
    map_kd: str | None = None
    uv_scale: tuple[float, float] = (1.0, 1.0)   # map_Kd -s
    uv_offset: tuple[float, float] = (0.0, 0.0)  # map_Kd -o
    opacity: float | None = None                 # d (or 1 - Tr)
    map_d: str | None = None


_COMMENT = re.compile(r"(?:^|\s)#.*$")  # '#' inside a file name (tex#1.png) is kept


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def parse_map_statement(body: str) -> tuple[str, dict[str, list[str]]]:
    """`map_Kd [options] file name.png` body -> (file reference, {option: args})."""
    toks = list(re.finditer(r"\S+", body))
    opts: dict[str, list[str]] = {}
    i = 0
    while i < len(toks):
        name = toks[i].group().lower()
        if name not in _MAP_OPTIONS:
            break
        j = i + 1
        if name in ("-o", "-s", "-t"):
            while j < len(toks) and j - i <= 3 and _is_number(toks[j].group()):
                j += 1
        else:
            j = min(i + 1 + _MAP_OPTIONS[name], len(toks))
        opts[name] = [t.group() for t in toks[i + 1:j]]
        i = j
    ref = body[toks[i].start():].strip() if i < len(toks) else ""
    return ref, opts


def parse_mtl(text: str) -> tuple[dict[str, MtlMaterial], list[str]]:
    """MTL text -> ({name: MtlMaterial}, warnings). Keywords are case-insensitive.

    Unknown statements are ignored; a later `newmtl` with the same name replaces the earlier.
    """
    mats: dict[str, MtlMaterial] = {}
    warnings: list[str] = []
    cur: MtlMaterial | None = None
    for lineno, line in enumerate(text.splitlines(), 1):  # MTL files are a few dozen lines
        line = _COMMENT.sub("", line).strip()
        if not line:
            continue
        parts = line.split(None, 1)
        key = parts[0].lower()
        rest = parts[1].strip() if len(parts) > 1 else ""
        if key == "newmtl":
            cur = MtlMaterial(name=rest)
            mats[rest] = cur
        elif cur is None:
            continue
        elif key == "kd":
            _mtl_kd(cur, rest, lineno, warnings)
        elif key == "map_kd":
            _mtl_map_kd(cur, rest, lineno, warnings)
        elif key in ("d", "tr") and rest.split() and _is_number(rest.split()[0]):
            val = float(rest.split()[0])
            if np.isfinite(val):
                cur.opacity = val if key == "d" else 1.0 - val
            else:
                warnings.append(f"material {quote_ref(cur.name)}: {parts[0]} on line {lineno} is "
                                f"not finite; ignored")
        elif key == "map_d":
            ref, _ = parse_map_statement(rest)
            cur.map_d = ref or None
    return mats, warnings


def _mtl_kd(cur: MtlMaterial, rest: str, lineno: int, warnings: list[str]) -> None:
    """`Kd r g b` (or one grey value), clipped to [0, 1]; anything else a warning."""
    vals = rest.split()
    if vals and all(_is_number(v) for v in vals[:3]):
        nums = [float(v) for v in vals[:3]]
        if len(nums) == 1:
            nums *= 3
        if len(nums) == 3 and all(np.isfinite(nums)):
            cur.kd = tuple(float(np.clip(v, 0.0, 1.0)) for v in nums)
        else:
            warnings.append(f"material {quote_ref(cur.name)}: bad Kd on line {lineno} "
                            f"ignored (not 1 or 3 finite numbers)")
    else:
        warnings.append(f"material {quote_ref(cur.name)}: unsupported Kd on line "
                        f"{lineno} ignored (not numbers)")


def _mtl_map_kd(cur: MtlMaterial, rest: str, lineno: int, warnings: list[str]) -> None:
    """`map_Kd [-s u v] [-o u v] ... file`: the reference and the UV scale / offset."""
    ref, opts = parse_map_statement(rest)
    if ref:
        cur.map_kd = ref
    for opt, attr in (("-s", "uv_scale"), ("-o", "uv_offset")):
        if opt in opts and opts[opt]:
            vals = [float(v) for v in opts[opt]]
            default = getattr(cur, attr)
            if not np.isfinite(vals).all():  # nan, inf, 1e400
                warnings.append(f"material {quote_ref(cur.name)}: map_Kd {opt} on line "
                                f"{lineno} is not finite; default {default} used")
                continue
            setattr(cur, attr, (vals[0], vals[1] if len(vals) > 1 else default[1]))


# ---------------------------------------------------------------- OFF (Object File Format)

_OFF_HEADER = re.compile(r"^(ST)?(C)?(N)?(4)?(n)?OFF$")
_LINE = re.compile(r"^[ \t]*([^\s#][^\n#]*)", re.M)  # non-empty, comment-free line bodies


@dataclass
class OffData:
    """Parsed OFF geometry; polygons fan-triangulated."""

    vertices: np.ndarray                 # (V, 3) float64
    vertex_colors: np.ndarray | None     # (V, 3) float64 in [0, 1] (COFF)
    faces: np.ndarray                    # (F, 3) int64
    face_colors: np.ndarray | None       # (F, 3) float64 in [0, 1], per triangle
    n_short: int = 0                     # polygons with fewer than 3 corners (dropped)


def _unit(rgb: np.ndarray) -> np.ndarray:
    """Colours written as 0..255 or 0..1 -> [0, 1]."""
    return np.clip(rgb / 255.0 if rgb.max(initial=0.0) > 1.0 else rgb, 0.0, 1.0)


def parse_off(text: str) -> OffData:
    """OFF / COFF / NOFF / STOFF text -> OffData. Raises ObjSyntaxError when malformed.

    Vertex colours (C prefix) and per-face colours (numbers after a face's indices) are kept.
    """
    found = _LINE.findall(text)
    lines = np.empty(len(found), dtype=object)
    lines[:] = found
    if not len(lines):
        raise ObjSyntaxError("no OFF header")
    head = lines[0].split()
    m = _OFF_HEADER.match(head[0]) if head else None
    if m is None:
        kind = "binary" if any(not c.isprintable() for c in head[0]) else "text"
        raise ObjSyntaxError(f"not an OFF file (bad header at byte 0, {kind})")
    if m.group(4) or m.group(5) or (len(head) > 1 and head[1].upper() == "BINARY"):
        raise ObjSyntaxError("only 3D text OFF is supported")
    counts_tok = head[1:] if len(head) > 1 else (lines[1].split() if len(lines) > 1 else [])
    body = 1 if len(head) > 1 else 2
    try:
        nv, nf = int(counts_tok[0]), int(counts_tok[1])
    except (IndexError, ValueError):
        raise ObjSyntaxError("bad OFF vertex/face count line") from None
    if nv < 0 or nf < 0:
        raise ObjSyntaxError("negative OFF counts")
    if len(lines) < body + nv + nf:
        raise ObjSyntaxError(f"truncated: header promises {nv} vertices and {nf} faces, "
                             f"the file has {len(lines) - body} data lines")

    values, start, counts = _numeric_rows(lines[body:body + nv], "vertex")
    if (counts < 3).any():
        raise ObjSyntaxError("an OFF vertex line has fewer than 3 coordinates")
    vertices = values[start[:, None] + np.arange(3)].reshape(-1, 3)
    vertex_colors = None
    col0 = 3 + (3 if m.group(3) else 0)
    if m.group(2) and len(counts) and (counts >= col0 + 3).all():
        vertex_colors = _unit(values[start[:, None] + np.arange(col0, col0 + 3)])

    values, start, counts = _numeric_rows(lines[body + nv:body + nv + nf], "face")
    n = values[start].astype(np.int64) if len(start) else np.zeros(0, np.int64)
    if len(start) and ((values[start] != n) | (n < 0) | (counts < n + 1)).any():
        raise ObjSyntaxError("an OFF face line is shorter than its corner count")
    # corner values sit right after each row's count: gather them back to back
    corner_pos = np.repeat(start + 1, n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
    idx_f = values[corner_pos]
    idx = idx_f.astype(np.int64)
    if (idx != idx_f).any() or (idx < 0).any() or (idx >= nv).any():
        raise ObjSyntaxError(f"OFF face index out of range ({nv} vertices)")
    corner_ids, tri_row = fan_triangulate(n)
    faces = idx[corner_ids] if len(corner_ids) else np.zeros((0, 3), np.int64)
    face_colors = None
    extra = counts - 1 - n
    if len(extra) and (extra >= 3).all():
        rgb = values[(start + 1 + n)[:, None] + np.arange(3)]
        face_colors = _unit(rgb)[tri_row]
    return OffData(vertices, vertex_colors, faces, face_colors, int((n < 3).sum()))
