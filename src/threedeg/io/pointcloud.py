"""Point clouds: PCD (ascii, binary, binary_compressed), PLY (ascii, binary), KITTI .bin, .npy.

A cloud is a ``PointCloud``: ``xyz`` (N, 3) float32 and optional per-point ``fields`` (intensity, ring,
time …). NaN/inf points are dropped on reading. Every malformed file raises ``InputError`` with the
file name and the problem; nothing is returned half-read.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from threedeg.errors import InputError
from threedeg.io.files import require_regular_file

SUFFIXES = (".pcd", ".ply", ".bin", ".npy")


@dataclass
class PointCloud:
    xyz: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        self.xyz = np.ascontiguousarray(self.xyz, dtype=np.float32).reshape(-1, 3)
        for k, v in self.fields.items():
            if len(v) != len(self.xyz):
                raise ValueError(f"field {k} has {len(v)} values for {len(self.xyz)} points")

    def __len__(self) -> int:
        return len(self.xyz)

    def select(self, mask: np.ndarray) -> PointCloud:
        return PointCloud(self.xyz[mask], {k: v[mask] for k, v in self.fields.items()})

    def finite(self) -> PointCloud:
        ok = np.isfinite(self.xyz).all(axis=1)
        return self if ok.all() else self.select(ok)


def read_points(path: str | Path, allow_empty: bool = False) -> PointCloud:
    """Read a cloud, told apart by suffix; NaN/inf points dropped."""
    path = Path(path)
    suffix = path.suffix.lower()
    readers = {".pcd": _read_pcd, ".ply": _read_ply, ".bin": _read_kitti_bin, ".npy": _read_npy}
    if suffix not in readers:
        raise InputError(f"{path}: unknown point-cloud format '{suffix}' (use {', '.join(SUFFIXES)})")
    require_regular_file(path)
    try:
        # A compressed PCD map is read block by block (each freed once decoded): a 9 M-point map held whole,
        # its compressed copy and its columns at once peaked at 570 MB.
        data = None if suffix == ".pcd" else path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        cloud = _read_pcd_file(path) if data is None else readers[suffix](data)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    except OSError as exc:  # the PCD reader opens the file itself
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except (ValueError, IndexError, KeyError, TypeError, UnicodeDecodeError, OverflowError, MemoryError) as exc:
        raise InputError(f"{path}: malformed {suffix[1:].upper()} file ({exc})") from None
    cloud = cloud.finite()
    if len(cloud) == 0 and not allow_empty:
        raise InputError(f"{path}: the cloud has no valid points")
    return cloud


def write_points(path: str | Path, cloud: PointCloud | np.ndarray, encoding: str = "binary") -> None:
    """Write a cloud atomically (temp file + rename). ``encoding`` for PCD: ascii/binary/binary_compressed;
    for PLY: ascii/binary."""
    if not isinstance(cloud, PointCloud):
        arr = np.asarray(cloud)
        cloud = PointCloud(arr[:, :3], {"intensity": arr[:, 3]} if arr.shape[1] > 3 else {})
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".pcd":
        data = _pcd_bytes(cloud, encoding)
    elif suffix == ".ply":
        data = _ply_bytes(cloud, "binary" if encoding.startswith("binary") else "ascii")
    elif suffix == ".bin":
        inten = cloud.fields.get("intensity", np.zeros(len(cloud)))
        data = np.column_stack([cloud.xyz, inten]).astype("<f4").tobytes()
    elif suffix == ".npy":
        import io as _io

        buf = _io.BytesIO()
        arr = cloud.xyz if "intensity" not in cloud.fields else np.column_stack(
            [cloud.xyz, cloud.fields["intensity"]]).astype(np.float32)
        np.save(buf, arr)
        data = buf.getvalue()
    else:
        raise InputError(f"{path}: unknown point-cloud format '{suffix}'")
    atomic_write_bytes(path, data)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """``path`` holds ``data`` whole or is as it was (a temp file renamed over it; removed on an error or signal)."""
    from threedeg.io.outputs import staged_file

    with staged_file(Path(path)) as tmp:
        tmp.write_bytes(data)


def _split_fields(names: list[str], columns: dict[str, np.ndarray]) -> PointCloud:
    for axis in ("x", "y", "z"):
        if axis not in columns:
            raise InputError(f"no '{axis}' field (fields: {', '.join(names)})")
    xyz = np.column_stack([columns["x"], columns["y"], columns["z"]]).astype(np.float32, copy=False)
    extra = {}
    for name in names:
        if name in ("x", "y", "z", "_"):
            continue
        key = {"t": "time", "timestamp": "time", "reflectivity": "intensity"}.get(name, name)
        if key in extra:
            continue
        col = columns[name]
        extra[key] = col.astype(np.float32) if col.dtype.kind == "f" else col
    return PointCloud(xyz, extra)


# ---------------------------------------------------------------- PCD
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4",
              ("U", 8): "u8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}


def _pcd_header(data: bytes) -> tuple[dict[str, list[str]], int]:
    """The header's lines as {KEY: values}, and where the data starts."""
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise InputError("PCD header ends before DATA")
        line = data[pos:end].decode("ascii", errors="strict").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
        if len(header) > 32:
            raise InputError("PCD header too long")
    for k in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if k not in header:
            raise InputError(f"PCD header has no {k} line")
    return header, pos


def _pcd_layout(header: dict[str, list[str]]):
    """(field names, each padding field renamed apart; (numpy type, count) per field; counts; points)."""
    names = header["FIELDS"]
    n_fields = len(names)
    sizes = [int(s) for s in header["SIZE"]]
    types = [t.upper() for t in header["TYPE"]]
    counts = [int(c) for c in header.get("COUNT", ["1"] * n_fields)]
    if not (len(sizes) == len(types) == len(counts) == n_fields):
        raise InputError("PCD header: FIELDS, SIZE, TYPE and COUNT disagree in length")
    if "POINTS" in header:
        n_points = int(header["POINTS"][0])
    else:
        n_points = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
    if n_points < 0 or any(c < 1 for c in counts):
        raise InputError("PCD header: negative point count or field count")
    dtypes = []
    for s, t, c in zip(sizes, types, counts):
        if (t, s) not in _PCD_TYPES:
            raise InputError(f"PCD header: unsupported field type {t}{s}")
        dtypes.append((_PCD_TYPES[(t, s)], c))
    uniq = []
    for i, n in enumerate(names):
        uniq.append(n if n != "_" and n not in uniq else f"_pad{i}")
    return uniq, dtypes, counts, n_points


def _pcd_ascii(body: bytes, uniq, dtypes, counts, n_points: int) -> dict[str, np.ndarray]:
    text = body.decode("ascii").split("\n")
    rows = [ln for ln in (t.strip() for t in text) if ln]
    width = sum(counts)
    if len(rows) < n_points:
        raise InputError(f"header says {n_points} points, the file holds {len(rows)}")
    rows = rows[:n_points]
    try:
        table = np.array([r.split() for r in rows], dtype=np.float64) if rows else np.zeros((0, width))
    except ValueError:
        raise InputError("PCD ascii data: a row is not numeric or has the wrong number of values") from None
    if table.ndim != 2 or table.shape[1] != width:
        raise InputError(f"PCD ascii data: rows should have {width} values")
    cols: dict[str, np.ndarray] = {}
    off = 0
    for n, (dt, c) in zip(uniq, dtypes):
        cols[n] = table[:, off].astype(dt)
        off += c
    return cols


def _pcd_binary(body: bytes, uniq, dtypes, n_points: int) -> dict[str, np.ndarray]:
    rec = np.dtype([(n, "<" + dt, (c,)) if c > 1 else (n, "<" + dt) for n, (dt, c) in zip(uniq, dtypes)])
    need = rec.itemsize * n_points
    if len(body) < need:
        raise InputError(f"header says {n_points} points ({need} bytes), the file holds {len(body)} bytes")
    arr = np.frombuffer(body, dtype=rec, count=n_points)
    return {n: (arr[n] if arr[n].ndim == 1 else arr[n][:, 0]) for n in uniq}


def _read_pcd_file(path: Path) -> PointCloud:
    """``_read_pcd`` of a file; a binary_compressed block is read on its own, so that the file is never held
    twice (bytes cannot be sliced without a copy, and python-lzf takes no memoryview)."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
        try:
            header, pos = _pcd_header(head)
        except InputError:
            if len(head) < 1 << 16:
                raise
            header = None  # a header longer than 64 KiB: read as a whole (and refused there if it is bad)
        if header is None or header["DATA"][0].lower() != "binary_compressed":
            f.seek(0)
            return _read_pcd(f.read())
        uniq, dtypes, _, n_points = _pcd_layout(header)
        f.seek(pos)
        cols = _pcd_compressed(f.read(8), uniq, dtypes, n_points, block_from=f)
    names_clean = [n for n in uniq if not n.startswith("_pad")]
    return _split_fields(names_clean, {n: cols[n] for n in names_clean})


def _pcd_compressed(body: bytes, uniq, dtypes, n_points: int, block_from=None) -> dict[str, np.ndarray]:
    """``body``: the 8-byte sizes and the compressed block, or the sizes alone and ``block_from`` a file
    positioned at the block."""
    import lzf

    if len(body) < 8:
        raise InputError("binary_compressed data shorter than its 8-byte size header")
    comp_size, raw_size = np.frombuffer(body[:8], dtype="<u4")
    expected = sum(np.dtype(dt).itemsize * c for dt, c in dtypes) * n_points
    if raw_size != expected:
        raise InputError(f"header says {n_points} points ({expected} bytes), compressed block holds {raw_size}")
    # LZF turns at most 3 input bytes into 264 output bytes (a maximal back-reference), so a larger
    # stated size is a lie; refusing it keeps a 100-byte file from allocating gigabytes.
    if raw_size > 88 * int(comp_size) + 32:
        raise InputError(f"compressed block of {comp_size} bytes cannot hold the stated {raw_size} bytes")
    block = bytes(body[8:8 + comp_size]) if block_from is None else block_from.read(int(comp_size))
    if len(block) < comp_size:
        raise InputError("compressed block is truncated")
    raw = lzf.decompress(block, int(raw_size)) if raw_size else b""
    del block  # the compressed copy is not needed once decoded
    if raw is None or len(raw) != raw_size:
        raise InputError("compressed block does not decompress to its stated size")
    cols: dict[str, np.ndarray] = {}
    off = 0
    for n, (dt, c) in zip(uniq, dtypes):
        nbytes = np.dtype(dt).itemsize * c * n_points
        col = np.frombuffer(raw, dtype="<" + dt, count=c * n_points, offset=off).reshape(n_points, c)
        cols[n] = col[:, 0]
        off += nbytes
    return cols


def _read_pcd(data: bytes) -> PointCloud:
    header, pos = _pcd_header(data)
    uniq, dtypes, counts, n_points = _pcd_layout(header)
    kind = header["DATA"][0].lower()
    body = memoryview(data)[pos:]  # a view: a slice of the bytes would copy a whole map once more
    if kind == "ascii":
        cols = _pcd_ascii(bytes(body), uniq, dtypes, counts, n_points)
    elif kind == "binary":
        cols = _pcd_binary(body, uniq, dtypes, n_points)
    elif kind == "binary_compressed":
        cols = _pcd_compressed(body, uniq, dtypes, n_points)
    else:
        raise InputError(f"PCD DATA '{kind}' is not ascii, binary or binary_compressed")
    names_clean = [n for n in uniq if not n.startswith("_pad")]
    return _split_fields(names_clean, {n: cols[n] for n in names_clean})


def _pcd_columns(cloud: PointCloud):
    names = ["x", "y", "z"]
    arrays = [cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]]
    for k, v in cloud.fields.items():
        names.append(k)
        arrays.append(np.asarray(v))
    return names, arrays


def _pcd_type(a: np.ndarray) -> tuple[str, int, str]:
    dt = a.dtype
    if dt.kind == "f":
        dt = np.dtype("f4") if dt.itemsize <= 4 else np.dtype("f8")
    kind = {"f": "F", "u": "U", "i": "I", "b": "U"}[dt.kind]
    if dt.kind == "b":
        dt = np.dtype("u1")
    return kind, dt.itemsize, "<" + dt.str[1:]


def _pcd_bytes(cloud: PointCloud, encoding: str) -> bytes:
    names, arrays = _pcd_columns(cloud)
    types = [_pcd_type(a) for a in arrays]
    n = len(cloud)
    head = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(names)}\nSIZE {' '.join(str(t[1]) for t in types)}\n"
        f"TYPE {' '.join(t[0] for t in types)}\nCOUNT {' '.join('1' for _ in names)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {encoding}\n"
    ).encode("ascii")
    if encoding == "ascii":
        fmts = ["%.9g" if t[0] == "F" else "%d" for t in types]
        import io as _io

        buf = _io.StringIO()
        if n:
            table = np.column_stack([a.astype(np.float64) for a in arrays])
            np.savetxt(buf, table, fmt=fmts)
        return head + buf.getvalue().encode("ascii")
    if encoding == "binary":
        rec = np.dtype([(nm, t[2]) for nm, t in zip(names, types)])
        arr = np.empty(n, dtype=rec)
        for nm, a in zip(names, arrays):
            arr[nm] = a
        return head + arr.tobytes()
    if encoding == "binary_compressed":
        import lzf

        raw = b"".join(np.ascontiguousarray(a, dtype=t[2]).tobytes() for a, t in zip(arrays, types))
        # python-lzf returns None when the output would exceed max_len (default: the input's size), so give
        # it LZF's worst case (one extra byte per 32 literals) rather than fall back to literals.
        comp = lzf.compress(raw, len(raw) + len(raw) // 32 + 64) if raw else b""
        if comp is None:
            comp = _lzf_literal(raw)
        return head + np.array([len(comp), len(raw)], dtype="<u4").tobytes() + comp
    raise InputError(f"unknown PCD encoding '{encoding}' (ascii, binary, binary_compressed)")


def _lzf_literal(raw: bytes) -> bytes:
    out = bytearray()
    for i in range(0, len(raw), 32):
        chunk = raw[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


# ---------------------------------------------------------------- PLY
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_ply(data: bytes) -> PointCloud:
    if not data.startswith(b"ply"):
        raise InputError("not a PLY file (no 'ply' magic)")
    end = data.find(b"end_header")
    if end < 0:
        raise InputError("PLY header has no end_header")
    nl = data.find(b"\n", end)
    body = data[nl + 1:] if nl >= 0 else b""
    lines = data[:end].decode("ascii").splitlines()
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for ln in lines[1:]:
        parts = ln.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property":
            if not elements:
                raise InputError("PLY property before any element")
            if parts[1] == "list":
                elements[-1][2].append((parts[-1], "list:" + parts[2] + ":" + parts[3]))
            else:
                if parts[1] not in _PLY_TYPES:
                    raise InputError(f"PLY property type '{parts[1]}' unknown")
                elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"PLY format '{fmt}' unknown")
    if not elements or elements[0][0] != "vertex":
        raise InputError("PLY file has no leading vertex element")
    _, n, props = elements[0]
    if n < 0:
        raise InputError("PLY vertex count is negative")
    if any(t.startswith("list:") for _, t in props):
        raise InputError("PLY vertex element with list properties is not supported")
    names = [p for p, _ in props]
    if fmt == "ascii":
        rows = [r for r in body.decode("ascii").split("\n") if r.strip()]
        if len(rows) < n:
            raise InputError(f"header says {n} vertices, the file holds {len(rows)} rows")
        try:
            table = np.array([r.split()[: len(props)] for r in rows[:n]], dtype=np.float64)
        except ValueError:
            raise InputError("PLY ascii data: a row is not numeric or is short") from None
        if n and (table.ndim != 2 or table.shape[1] != len(props)):
            raise InputError(f"PLY ascii rows should have {len(props)} values")
        table = table.reshape(n, len(props))
        cols = {nm: table[:, i].astype(t) for i, (nm, t) in enumerate(props)}
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        rec = np.dtype([(nm, order + t) for nm, t in props])
        if len(body) < rec.itemsize * n:
            raise InputError(f"header says {n} vertices ({rec.itemsize * n} bytes), the file holds {len(body)}")
        arr = np.frombuffer(body, dtype=rec, count=n)
        cols = {nm: arr[nm].astype(arr[nm].dtype.newbyteorder("=")) for nm in names}
    return _split_fields(names, cols)


def _ply_bytes(cloud: PointCloud, encoding: str) -> bytes:
    names, arrays = _pcd_columns(cloud)
    inv = {"f4": "float", "f8": "double", "u1": "uchar", "i1": "char", "u2": "ushort", "i2": "short",
           "u4": "uint", "i4": "int"}
    types = []
    for a in arrays:
        dt = a.dtype if a.dtype.kind != "f" or a.dtype.itemsize >= 4 else np.dtype("f4")
        if dt.kind == "b" or dt.str[1:] not in inv:
            dt = np.dtype("f8") if dt.kind == "f" else np.dtype("i4")
        types.append(dt.str[1:])
    fmt = "binary_little_endian" if encoding == "binary" else "ascii"
    head = f"ply\nformat {fmt} 1.0\nelement vertex {len(cloud)}\n"
    head += "".join(f"property {inv[t]} {nm}\n" for nm, t in zip(names, types)) + "end_header\n"
    if fmt == "ascii":
        import io as _io

        buf = _io.StringIO()
        if len(cloud):
            np.savetxt(buf, np.column_stack([a.astype(np.float64) for a in arrays]),
                       fmt=["%.9g" if t[0] == "f" else "%d" for t in types])
        return head.encode() + buf.getvalue().encode()
    rec = np.dtype([(nm, "<" + t) for nm, t in zip(names, types)])
    arr = np.empty(len(cloud), dtype=rec)
    for nm, a in zip(names, arrays):
        arr[nm] = a
    return head.encode() + arr.tobytes()


# ---------------------------------------------------------------- KITTI / NPY
def _read_kitti_bin(data: bytes) -> PointCloud:
    if len(data) % 16:
        raise InputError(f"KITTI .bin size {len(data)} is not a multiple of 16 bytes (x y z i float32)")
    arr = np.frombuffer(data, dtype="<f4").reshape(-1, 4)
    return PointCloud(arr[:, :3], {"intensity": arr[:, 3].copy()})


def _read_npy(data: bytes) -> PointCloud:
    import io as _io

    try:
        arr = np.load(_io.BytesIO(data), allow_pickle=False)
    except Exception as exc:  # a damaged header makes numpy's parser raise EOFError, TokenError, SyntaxError …
        raise InputError(f"not a valid .npy array ({exc.__class__.__name__})") from None
    if arr.ndim != 2 or arr.shape[1] not in (3, 4) or arr.dtype.kind not in "fiu":
        raise InputError(f"expected an N×3 or N×4 numeric array, got {arr.dtype} {arr.shape}")
    arr = arr.astype(np.float32)
    return PointCloud(arr[:, :3], {"intensity": arr[:, 3]} if arr.shape[1] == 4 else {})


def list_scans(folder: str | Path) -> list[Path]:
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in SUFFIXES and not p.name.startswith("."))
    return sorted(files, key=lambda p: (len(re.sub(r"\D", "", p.stem)), p.stem))
