"""The glTF 2.0 container: GLB chunks or JSON, buffers and typed, validated accessors; the
codes and the normal helper the writer shares."""

from __future__ import annotations

import base64
import json
import struct
from pathlib import Path

import numpy as np

from ._binary import FormatError, OpenFile

GLB_MAGIC = b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
# componentType -> numpy dtype, accessor type -> components per element
COMPONENTS = {5120: "i1", 5121: "u1", 5122: "i2", 5123: "u2", 5125: "u4", 5126: "f4"}
TYPES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


class FileBytes:
    """A file's bytes `offset .. offset + length`, read where they are asked for (`b[a:b]`,
    a positioned read on the file opened once): a buffer of a long animation is read a
    range of keys at a time. The file stays the one opened if it is replaced by another (as
    atomic writers do); a file cut short while it is read is a `FormatError` naming it (a
    memory map would end the process with a bus error). Raises `OSError` at once when the
    file cannot be opened."""

    def __init__(self, path: Path, offset: int = 0, length: int | None = None, file=None):
        self.path, self.offset = path, offset
        self.file = OpenFile(path) if file is None else file
        self.length = self.file.size() - offset if length is None else length

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, part: slice) -> bytes:
        a, b, _ = part.indices(self.length)
        if b <= a:
            return b""
        got = self.file.pread(b - a, self.offset + a)
        if len(got) != b - a:
            raise FormatError(
                f"the file ends within bytes {a}..{b}: it changed while it was read",
                path=self.path,
                field="buffer",
                offset=self.offset + a,
            )
        return got

    def __bytes__(self) -> bytes:
        return self[0 : self.length]

    def part(self, a: int, b: int) -> FileBytes:
        return FileBytes(self.path, self.offset + a, b - a, self.file)


def _part(raw, a: int, b: int):
    """Bytes `a:b` of a buffer without a copy (a view, or a `FileBytes` range)."""
    return raw.part(a, b) if isinstance(raw, FileBytes) else memoryview(raw)[a:b]


class GltfFile:
    """A glTF file read from `path`: the parsed JSON, the buffers' bytes, and typed access
    that raises `FormatError` naming the field.

    With `mapped`, the file and its buffer files are not read but opened (`FileBytes`):
    `rows` then reads an accessor's rows where they lie, so a long animation is read a chunk
    at a time.
    """

    def __init__(self, path: Path, mapped: bool = False):
        self.path = path
        self.mapped = mapped
        raw = FileBytes(path) if mapped else path.read_bytes()
        self.bin_offset: int | None = None
        if bytes(raw[:4]) == GLB_MAGIC or path.suffix.lower() == ".glb":
            self.doc, self.bin = self._parse_glb(raw)
        else:
            try:
                self.doc = json.loads(bytes(raw).decode("utf-8-sig"))
            except (UnicodeDecodeError, json.JSONDecodeError) as e:
                raise self.error(f"not valid glTF JSON ({e})", "json") from None
            self.bin = None
        if not isinstance(self.doc, dict):
            raise self.error("the JSON is not an object", "json")
        version = str(self.require(self.doc, "asset", dict, "asset").get("version", ""))
        if not version.startswith("2."):
            raise self.error(f"unsupported glTF version {version!r} (need 2.x)", "asset.version")
        self.buffers = [self._buffer(i) for i in range(len(self.doc.get("buffers", [])))]
        self._cache: dict[int, np.ndarray] = {}

    def error(self, message: str, field: str, offset: int | None = None) -> FormatError:
        return FormatError(message, path=self.path, field=field, offset=offset)

    def _parse_glb(self, raw: bytes):
        if len(raw) < 12:
            raise self.error(
                f"file of {len(raw)} bytes is shorter than the 12-byte GLB header", "header", 0
            )
        magic, version, length = struct.unpack("<4sII", raw[0:12])
        if magic != GLB_MAGIC:
            raise self.error(f"bad magic {magic!r}, expected {GLB_MAGIC!r}", "header.magic", 0)
        if version != 2:
            raise self.error(f"unsupported GLB version {version} (need 2)", "header.version", 4)
        if length != len(raw):
            raise self.error(
                f"header says {length} bytes but the file has {len(raw)} (truncated?)",
                "header.length",
                8,
            )
        pos, chunks = 12, []
        while pos < len(raw):
            if pos + 8 > len(raw):
                raise self.error("truncated chunk header", f"chunks[{len(chunks)}]", pos)
            clen, ctype = struct.unpack("<II", raw[pos : pos + 8])
            if pos + 8 + clen > len(raw):
                raise self.error(
                    f"chunk of {clen} bytes does not fit the {len(raw) - pos - 8} bytes left",
                    f"chunks[{len(chunks)}].length",
                    pos,
                )
            chunks.append((ctype, pos + 8, _part(raw, pos + 8, pos + 8 + clen)))
            pos += 8 + clen
        if not chunks or chunks[0][0] != CHUNK_JSON:
            raise self.error("the first chunk is not JSON", "chunks[0].type", 16)
        try:
            doc = json.loads(bytes(chunks[0][2]).decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise self.error(f"JSON chunk is not valid JSON ({e})", "chunks[0]", 20) from None
        binary = None
        for ctype, start, data in chunks[1:]:
            if ctype == CHUNK_BIN:
                binary, self.bin_offset = data, start
                break
        return doc, binary

    def require(self, obj: dict, key: str, kind, field: str):
        if key not in obj:
            raise self.error(f"missing required property {key!r}", field)
        value = obj[key]
        if kind is int and isinstance(value, bool) or not isinstance(value, kind):
            raise self.error(f"expected {kind.__name__}, got {type(value).__name__}", field)
        return value

    def index(self, obj: dict, key: str, collection: str, field: str) -> int:
        i = self.require(obj, key, int, f"{field}.{key}")
        n = len(self.doc.get(collection, []))
        if not 0 <= i < n:
            raise self.error(f"index {i} out of range for {n} {collection}", f"{field}.{key}")
        return i

    def _buffer(self, i: int) -> bytes:
        b = self.doc["buffers"][i]
        field = f"buffers[{i}]"
        length = self.require(b, "byteLength", int, f"{field}.byteLength")
        uri = b.get("uri")
        if uri is None:
            if i != 0 or self.bin is None:
                raise self.error("buffer without uri needs the GLB BIN chunk", field)
            data = self.bin
        elif uri.startswith("data:"):
            try:
                data = base64.b64decode(uri.split(",", 1)[1], validate=True)
            except (IndexError, ValueError) as e:
                raise self.error(f"bad base64 data URI ({e})", f"{field}.uri") from None
        else:
            from urllib.parse import unquote

            # A buffer file sits in the glTF's folder or below it: an absolute path, another
            # scheme or `..` out of the folder would read a file the glTF does not own (an
            # uploaded file could name any file of the machine).
            name = unquote(uri)
            folder = self.path.parent.resolve()
            target = (folder / name).resolve()
            if ":" in name.split("/", 1)[0] or not target.is_relative_to(folder):
                raise self.error(
                    f"buffer uri {uri!r} is outside the file's folder (only files in it, or "
                    "data: URIs, are read)",
                    f"{field}.uri",
                )
            try:
                data = FileBytes(target) if self.mapped else target.read_bytes()
            except OSError as e:
                raise self.error(
                    f"cannot read buffer file {target} ({e.strerror})", f"{field}.uri"
                ) from None
        if len(data) < length:
            raise self.error(
                f"byteLength {length} but only {len(data)} bytes are present (truncated?)",
                f"{field}.byteLength",
            )
        return data

    def file_offset(self, buffer: int, offset: int) -> int | None:
        uri = self.doc["buffers"][buffer].get("uri")
        return self.bin_offset + offset if uri is None and self.bin_offset is not None else None

    def accessor(self, i: int, field: str) -> np.ndarray:
        """Accessor `i` as `(count, components)` (float64 for floats and normalized ints)."""
        if i in self._cache:
            return self._cache[i]
        out = self.rows(i, field, 0, self.count(i, field))
        self._cache[i] = out
        return out

    def count(self, i: int, field: str) -> int:
        """Accessor `i`'s element count, its header checked."""
        return self._header(i, field)[3]

    def components(self, i: int, field: str) -> int:
        return self._header(i, field)[2]

    def _header(self, i: int, field: str):
        n_acc = len(self.doc.get("accessors", []))
        if not isinstance(i, int) or not 0 <= i < n_acc:
            raise self.error(f"accessor index {i} out of range for {n_acc} accessors", field)
        a = self.doc["accessors"][i]
        af = f"accessors[{i}]"
        ctype = self.require(a, "componentType", int, f"{af}.componentType")
        if ctype not in COMPONENTS:
            raise self.error(f"unknown componentType {ctype}", f"{af}.componentType")
        atype = self.require(a, "type", str, f"{af}.type")
        if atype not in TYPES:
            raise self.error(f"unknown type {atype!r}", f"{af}.type")
        count = self.require(a, "count", int, f"{af}.count")
        if count < 1:
            raise self.error(f"count {count} must be at least 1", f"{af}.count")
        dt = np.dtype(COMPONENTS[ctype]).newbyteorder("<")
        return a, af, TYPES[atype], count, dt

    def rows(self, i: int, field: str, lo: int, hi: int) -> np.ndarray:
        """Rows `lo:hi` of accessor `i`, converted and checked as `accessor` does (a sparse
        accessor is read whole, then cut)."""
        a, af, ncomp, count, dt = self._header(i, field)
        if "sparse" in a and (lo, hi) != (0, count):  # read whole once, kept: rare in motion
            return self.accessor(i, field)[lo:hi]
        if "sparse" in a:
            out = self._view_data(a, af, dt, ncomp, count) if "bufferView" in a else None
            if out is None:
                out = np.zeros((count, ncomp), dt)
            out = self._sparse(a, af, out, dt, ncomp, count)
        elif "bufferView" in a:
            out = self._view_data(a, af, dt, ncomp, count, lo, hi)
        else:
            out = np.zeros((hi - lo, ncomp), dt)
        if a.get("normalized", False):
            out = self._denormalize(out)
        elif dt.kind == "f":
            out = out.astype(np.float64)
        else:
            out = out.astype(np.int64)
        if out.dtype.kind == "f" and not np.all(np.isfinite(out)):
            bad = lo + int(np.argwhere(~np.isfinite(out))[0][0])
            raise self.error(f"non-finite value (NaN or inf) in element {bad}", af)
        return out

    def _view_data(self, a, af, dt, ncomp, count, lo: int = 0, hi: int | None = None):
        v = self.index(a, "bufferView", "bufferViews", af)
        view = self.doc["bufferViews"][v]
        vf = f"bufferViews[{v}]"
        b = self.index(view, "buffer", "buffers", vf)
        vlen = self.require(view, "byteLength", int, f"{vf}.byteLength")
        voff = view.get("byteOffset", 0)
        buf = self.buffers[b]
        if voff < 0 or voff + vlen > len(buf):
            raise self.error(
                f"bytes {voff}..{voff + vlen} do not fit buffer {b} of {len(buf)} bytes",
                vf,
                self.file_offset(b, voff),
            )
        aoff = a.get("byteOffset", 0)
        elem = dt.itemsize * ncomp
        if a["type"].startswith("MAT") and dt.itemsize < 4:
            raise self.error("padded matrix layouts are not supported", f"{af}.type")
        stride = view.get("byteStride", elem) or elem
        if stride < elem:
            raise self.error(
                f"byteStride {stride} is smaller than the element size {elem}", f"{vf}.byteStride"
            )
        need = aoff + stride * (count - 1) + elem
        if aoff < 0 or need > vlen:
            raise self.error(
                f"count {count} x stride {stride} from offset {aoff} needs {need} bytes but the "
                f"view has {vlen}",
                f"{af}.count",
                self.file_offset(b, voff + aoff),
            )
        hi = count if hi is None else hi
        start, m = voff + aoff + lo * stride, hi - lo
        if m <= 0:
            return np.zeros((0, ncomp), dt)
        if isinstance(buf, FileBytes):  # only the rows asked for are read
            buf, start = buf[start : start + stride * (m - 1) + elem], 0
        if stride == elem:
            return np.frombuffer(buf, dt, m * ncomp, start).reshape(m, ncomp).copy()
        rows = np.frombuffer(buf, np.uint8, stride * (m - 1) + elem, start)
        idx = (np.arange(m)[:, None] * stride + np.arange(elem)[None, :]).reshape(-1)
        return rows[idx].view(dt).reshape(m, ncomp).copy()

    def _sparse(self, a, af, out, dt, ncomp, count):
        sp = a["sparse"]
        sf = f"{af}.sparse"
        n = self.require(sp, "count", int, f"{sf}.count")
        if not 1 <= n <= count:
            raise self.error(f"sparse count {n} out of range 1..{count}", f"{sf}.count")
        ind, val = sp.get("indices", {}), sp.get("values", {})
        ictype = ind.get("componentType")
        if ictype not in (5121, 5123, 5125):
            raise self.error(
                f"bad sparse index componentType {ictype}", f"{sf}.indices.componentType"
            )
        fake_i = {
            "bufferView": ind.get("bufferView"),
            "byteOffset": ind.get("byteOffset", 0),
            "type": "SCALAR",
        }
        fake_v = {
            "bufferView": val.get("bufferView"),
            "byteOffset": val.get("byteOffset", 0),
            "type": a["type"],
        }
        idx = self._view_data(
            fake_i, f"{sf}.indices", np.dtype(COMPONENTS[ictype]).newbyteorder("<"), 1, n
        )
        vals = self._view_data(fake_v, f"{sf}.values", dt, ncomp, n)
        idx = idx[:, 0].astype(np.int64)
        if idx.max() >= count:
            raise self.error(
                f"sparse index {int(idx.max())} out of range for count {count}", f"{sf}.indices"
            )
        out = out.copy()
        out[idx] = vals
        return out

    @staticmethod
    def _denormalize(x):
        kind = x.dtype
        if kind == np.uint8:
            return x / 255.0
        if kind == np.uint16:
            return x / 65535.0
        if kind == np.int8:
            return np.maximum(x / 127.0, -1.0)
        if kind == np.int16:
            return np.maximum(x / 32767.0, -1.0)
        return x.astype(np.float64)


def unit_rows(n: np.ndarray) -> np.ndarray:
    """Rows of `n (..., 3)` scaled to unit length; zero rows become +z (normals of both the
    reader and the writer)."""
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(norm > 1e-30, n / np.where(norm > 1e-30, norm, 1.0), np.array([0.0, 0.0, 1.0]))
