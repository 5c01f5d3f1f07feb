"""PLY point clouds: header parsing, vectorised reading (memory-mapped for binary files) and writing.

Supported: `format ascii 1.0`, `binary_little_endian 1.0`, `binary_big_endian 1.0`; scalar property types
char/int8, uchar/uint8, short/int16, ushort/uint16, int/int32, uint/uint32, float/float32, double/float64 (and
int64/uint64, which some writers emit). `read_ply` returns the `vertex` element as a numpy structured array
(one field per property, file byte order); other elements are skipped, including list-valued ones (for a
binary file, list elements *before* `vertex` are walked to find its offset). List properties on `vertex`
itself are not supported (InputError).

No per-point Python loops: binary vertices are one `np.memmap` (nothing is read until used, so clouds larger
than memory can be streamed in slices), ascii vertices one `np.loadtxt`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ftjax.errors import InputError

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
    "int64": "i8", "uint64": "u8",
}
#: numpy dtype kind+size -> PLY type name written by write_ply
_WRITE_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
                "f4": "float", "f8": "double", "i8": "int64", "u8": "uint64", "b1": "uchar"}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_MAX_HEADER = 1 << 20


@dataclass(frozen=True)
class PlyElement:
    """One `element` of a PLY header.

    properties: (name, numpy type code like 'f4') for scalar properties; for a list property the type is
    ('list', count_code, item_code).
    """

    name: str
    count: int
    properties: list = field(default_factory=list)

    @property
    def has_lists(self) -> bool:
        return any(isinstance(t, tuple) for _, t in self.properties)

    def dtype(self, byte_order: str = "<") -> np.dtype:
        return np.dtype([(n, byte_order + t) for n, t in self.properties])


@dataclass(frozen=True)
class PlyHeader:
    """format: 'ascii' | 'binary_little_endian' | 'binary_big_endian'; data_offset: bytes before the body."""

    path: str
    format: str
    elements: list
    data_offset: int
    comments: list

    def element(self, name: str) -> PlyElement | None:
        return next((e for e in self.elements if e.name == name), None)


def read_ply_header(path: str | Path) -> PlyHeader:
    """Parse the header of a PLY file. Raises InputError naming the file and header line on a bad header."""
    path = str(path)
    try:
        with open(path, "rb") as f:
            head = f.read(_MAX_HEADER)
    except OSError as e:
        raise InputError(f"{path}: cannot read the PLY file ({e.strerror})") from None
    if not head.startswith(b"ply"):
        raise InputError(f"{path}: not a PLY file (it does not start with 'ply')")
    end = head.find(b"end_header")
    if end < 0:
        raise InputError(f"{path}: PLY header has no 'end_header' line (truncated or not a PLY file)")
    nl = head.find(b"\n", end)
    if nl < 0:
        raise InputError(f"{path}: PLY header's 'end_header' line is not terminated (truncated file)")
    lines = head[:end].decode("ascii", errors="replace").replace("\r", "").split("\n")
    fmt = None
    elements: list[PlyElement] = []
    comments: list[str] = []
    for lineno, line in enumerate(lines, start=1):
        toks = line.split()
        if not toks or lineno == 1 and toks == ["ply"]:
            continue
        key = toks[0]
        if key in ("comment", "obj_info"):
            comments.append(line.split(None, 1)[1] if len(toks) > 1 else "")
        elif key == "format":
            if len(toks) < 2 or toks[1] not in _FORMATS:
                raise InputError(f"{path}: header line {lineno}: unknown PLY format '{line.strip()}' (expected "
                                 f"ascii, binary_little_endian or binary_big_endian)")
            fmt = toks[1]
        elif key == "element":
            if len(toks) != 3 or not toks[2].isdigit():
                raise InputError(f"{path}: header line {lineno}: malformed '{line.strip()}' "
                                 f"(expected 'element NAME COUNT')")
            elements.append(PlyElement(toks[1], int(toks[2]), []))
        elif key == "property":
            if not elements:
                raise InputError(f"{path}: header line {lineno}: 'property' before any 'element'")
            if len(toks) == 3 and toks[1] in _TYPES:
                prop = (toks[2], _TYPES[toks[1]])
            elif len(toks) == 5 and toks[1] == "list" and toks[2] in _TYPES and toks[3] in _TYPES:
                prop = (toks[4], ("list", _TYPES[toks[2]], _TYPES[toks[3]]))
            else:
                raise InputError(f"{path}: header line {lineno}: unsupported property '{line.strip()}' "
                                 f"(types: {', '.join(sorted(set(_TYPES)))})")
            if any(n == prop[0] for n, _ in elements[-1].properties):
                raise InputError(f"{path}: header line {lineno}: property '{prop[0]}' appears twice in "
                                 f"element '{elements[-1].name}'")
            elements[-1].properties.append(prop)
        else:
            raise InputError(f"{path}: header line {lineno}: unknown PLY header keyword '{key}'")
    if fmt is None:
        raise InputError(f"{path}: PLY header has no 'format' line")
    return PlyHeader(path, fmt, elements, nl + 1, comments)


def _skip_binary_element(f, el: PlyElement, bo: str, path: str) -> None:
    """Advance f past a binary element (walks list-valued ones instance by instance: they precede
    `vertex` only in unusual files)."""
    if not el.has_lists:
        f.seek(el.count * el.dtype(bo).itemsize, os.SEEK_CUR)
        return
    for _ in range(el.count):
        for name, t in el.properties:
            if isinstance(t, tuple):
                cdt = np.dtype(bo + t[1])
                raw = f.read(cdt.itemsize)
                if len(raw) < cdt.itemsize:
                    raise InputError(f"{path}: truncated in element '{el.name}' (list property '{name}')")
                n = int(np.frombuffer(raw, cdt)[0])
                f.seek(n * np.dtype(t[2]).itemsize, os.SEEK_CUR)
            else:
                f.seek(np.dtype(t).itemsize, os.SEEK_CUR)


def read_ply(path: str | Path, element: str = "vertex", mmap: bool = True) -> np.ndarray:
    """The `element` (default `vertex`) of a PLY file as a structured array [N] (fields = property names).

    Binary files are memory-mapped read-only when `mmap` (slices are read lazily); ascii ones parsed at once.
    Raises InputError naming the file (and line for ascii) on malformed or truncated data.
    """
    hdr = read_ply_header(path)
    path = hdr.path
    el = hdr.element(element)
    if el is None:
        names = [e.name for e in hdr.elements]
        raise InputError(f"{path}: no '{element}' element in the PLY header (elements: {names})")
    if el.has_lists:
        lists = [n for n, t in el.properties if isinstance(t, tuple)]
        raise InputError(f"{path}: element '{element}' has list properties {lists}; only scalar properties are "
                         f"supported for points")
    if not el.properties:
        raise InputError(f"{path}: element '{element}' has no properties")
    idx = hdr.elements.index(el)

    if hdr.format == "ascii":
        return _read_ascii(hdr, idx)

    bo = _FORMATS[hdr.format]
    dt = el.dtype(bo)
    with open(path, "rb") as f:
        f.seek(hdr.data_offset)
        for prev in hdr.elements[:idx]:
            _skip_binary_element(f, prev, bo, path)
        offset = f.tell()
        size = f.seek(0, os.SEEK_END)
    need = el.count * dt.itemsize
    if size - offset < need:
        have = max(size - offset, 0) // dt.itemsize
        raise InputError(f"{path}: truncated: the header declares {el.count} '{element}' records of "
                         f"{dt.itemsize} bytes but the file holds only {have}")
    if el.count == 0:
        return np.zeros(0, dt)
    if mmap:
        return np.memmap(path, dtype=dt, mode="r", offset=offset, shape=(el.count,))
    with open(path, "rb") as f:
        f.seek(offset)
        return np.frombuffer(f.read(need), dt).copy()


def _read_ascii(hdr: PlyHeader, idx: int) -> np.ndarray:
    el = hdr.elements[idx]
    path = hdr.path
    with open(path, "rb") as f:
        f.seek(hdr.data_offset)
        body = f.read().decode("ascii", errors="replace")
    lines = body.splitlines()
    # every element instance is one line in an ascii PLY, list-valued or not
    start = sum(e.count for e in hdr.elements[:idx])
    first_line = _header_line_count(path, hdr) + 1 + start
    block = lines[start:start + el.count]
    if len(block) < el.count:
        raise InputError(f"{path}: truncated: the header declares {el.count} '{el.name}' lines but the file "
                         f"holds only {len(block)}")
    dt = el.dtype("<")
    if el.count == 0:
        return np.zeros(0, dt)
    ncol = len(el.properties)
    try:
        vals = np.loadtxt(block, dtype=np.float64, ndmin=2)
        if vals.shape[1] != ncol:
            raise ValueError
    except ValueError:
        for k, line in enumerate(block):  # only on error: find the offending line
            toks = line.split()
            if len(toks) != ncol:
                raise InputError(f"{path}:{first_line + k}: {len(toks)} values, the header declares {ncol} "
                                 f"properties {[n for n, _ in el.properties]}") from None
            for j, tok in enumerate(toks):
                try:
                    float(tok)
                except ValueError:
                    raise InputError(f"{path}:{first_line + k}: property '{el.properties[j][0]}' is '{tok}', "
                                     f"not a number") from None
        raise InputError(f"{path}: cannot parse the ascii '{el.name}' data") from None
    out = np.empty(el.count, dt)
    for j, (name, t) in enumerate(el.properties):
        out[name] = vals[:, j].astype(t)
    return out


def _header_line_count(path: str, hdr: PlyHeader) -> int:
    """Number of text lines in the header (for line numbers in ascii error messages)."""
    with open(path, "rb") as f:
        return f.read(hdr.data_offset).count(b"\n")


def write_ply(path: str | Path, fields: dict, binary: bool = True, big_endian: bool = False,
              element: str = "vertex", comments: list | None = None) -> None:
    """Write one element of equal-length 1-D arrays as a PLY file (atomically: a temporary file then rename).

    fields: name -> [N] array; its dtype picks the PLY type (bool -> uchar). binary: binary (little endian unless
    big_endian) or ascii (%.9g for float32, %.17g for float64 so values round-trip exactly).
    """
    path = str(path)
    names = list(fields)
    if not names:
        raise InputError(f"{path}: write_ply needs at least one field")
    arrays = []
    for n in names:
        a = np.asarray(fields[n])
        if a.ndim != 1:
            raise InputError(f"{path}: field '{n}' must be 1-D, got shape {a.shape}")
        if a.dtype == np.bool_:
            a = a.astype(np.uint8)
        code = a.dtype.kind + str(a.dtype.itemsize)
        if code not in _WRITE_NAMES:
            raise InputError(f"{path}: field '{n}' has dtype {a.dtype}, which PLY cannot store")
        arrays.append(a)
    n = len(arrays[0])
    if any(len(a) != n for a in arrays):
        raise InputError(f"{path}: fields have different lengths {[len(a) for a in arrays]}")
    fmt = ("binary_big_endian" if big_endian else "binary_little_endian") if binary else "ascii"
    head = ["ply", f"format {fmt} 1.0"] + [f"comment {c}" for c in (comments or [])]
    head.append(f"element {element} {n}")
    head += [f"property {_WRITE_NAMES[a.dtype.kind + str(a.dtype.itemsize)]} {nm}" for nm, a in zip(names, arrays)]
    head.append("end_header")
    tmp = path + ".tmp"
    try:
        with open(tmp, "wb") as f:
            f.write(("\n".join(head) + "\n").encode("ascii"))
            if binary:
                bo = ">" if big_endian else "<"
                rec = np.empty(n, [(nm, bo + a.dtype.kind + str(a.dtype.itemsize)) for nm, a in zip(names, arrays)])
                for nm, a in zip(names, arrays):
                    rec[nm] = a
                f.write(rec.tobytes())
            elif n:
                cols = np.empty((n, len(arrays)), object)
                fmts = []
                for j, a in enumerate(arrays):
                    fmts.append("%.17g" if a.dtype == np.float64 else "%.9g" if a.dtype.kind == "f" else "%d")
                    cols[:, j] = a
                np.savetxt(f, cols, fmt=fmts)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
