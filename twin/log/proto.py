"""Protobuf message types generated from FMU variable lists, their .proto text, and a fast encoder.

Every recorded FMU variable is a Real, so each instance's message is a proto3 message of ``double`` fields
numbered 1..n in the order given. Such a message's wire format is fixed: per field a varint key
((number << 3) | 1) followed by 8 little-endian bytes. ``RecordEncoder`` keeps that byte layout in a buffer
and writes the values in with two strided numpy views, which is ~20× faster than filling a generated message
object field by field; the bytes are exactly what protobuf would write with every field present (tests decode
them with the protobuf library). Knows nothing of the table.
"""
from __future__ import annotations

import functools
import re
import struct

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PACKAGE = "hltst.fmu"
_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _check_names(message: str, fields: list[str]) -> None:
    if not _IDENT.match(message):
        raise ValueError(f"{message!r} is not a valid protobuf message name")
    for f in fields:
        if not _IDENT.match(f):
            raise ValueError(f"{f!r} is not a valid protobuf field name")
    if len(set(fields)) != len(fields):
        raise ValueError(f"{message}: duplicate field names")


def file_descriptor(message: str, fields: list[str], package: str = PACKAGE) -> descriptor_pb2.FileDescriptorProto:
    """A proto3 file with one message of double fields (numbered 1..n)."""
    _check_names(message, fields)
    fd = descriptor_pb2.FileDescriptorProto(name=f"{package.replace('.', '/')}/{message}.proto", package=package,
                                            syntax="proto3")
    msg = fd.message_type.add(name=message)
    for i, name in enumerate(fields, start=1):
        msg.field.add(name=name, number=i, type=descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
                      label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL)
    return fd


def file_descriptor_set(fd: descriptor_pb2.FileDescriptorProto) -> bytes:
    """The self-describing schema of an MCAP protobuf channel."""
    return descriptor_pb2.FileDescriptorSet(file=[fd]).SerializeToString()


def proto_text(message: str, fields: list[str], package: str = PACKAGE, comments: dict | None = None) -> str:
    """The .proto source of ``file_descriptor`` (attached to logs for humans and other tools)."""
    _check_names(message, fields)
    lines = ['syntax = "proto3";', "", f"package {package};", "", f"message {message} {{"]
    for i, name in enumerate(fields, start=1):
        note = f"  // {comments[name]}" if comments and comments.get(name) else ""
        lines.append(f"  double {name} = {i};{note}")
    lines.append("}")
    return "\n".join(lines) + "\n"


def message_class(fd: descriptor_pb2.FileDescriptorProto, message: str):
    """A protobuf message class for decoding (own pool, so names never clash with other pools)."""
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{fd.package}.{message}"))


def _varint(value: int) -> bytes:
    """Protobuf base-128 varint (negative values as their 64-bit two's complement)."""
    if 0 <= value < 0x80:
        return _SMALL_VARINTS[value]
    out = bytearray()
    value &= (1 << 64) - 1
    while True:
        b = value & 0x7F
        value >>= 7
        if value:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


_SMALL_VARINTS = [bytes((i,)) for i in range(0x80)]


def _key_bytes(number: int) -> bytes:
    """Key of a 64-bit (wire type 1) field."""
    return _varint((number << 3) | 1)


class RecordEncoder:
    """Encodes n doubles as the protobuf message of ``file_descriptor`` (fields 1..n all present)."""

    def __init__(self, n_fields: int):
        if not 1 <= n_fields <= 2047:
            raise ValueError("RecordEncoder handles 1..2047 fields")
        self.n = n_fields
        n1 = min(n_fields, 15)
        n2 = n_fields - n1
        self._buf = bytearray(9 * n1 + 10 * n2)
        a = np.frombuffer(self._buf, dtype=np.dtype([("k", "u1"), ("v", "<f8")]), count=n1)
        a["k"] = [_key_bytes(i)[0] for i in range(1, n1 + 1)]
        self._va = a["v"]
        self._vb = None
        if n2:
            b = np.frombuffer(self._buf, dtype=np.dtype([("k", "u1", 2), ("v", "<f8")]), count=n2, offset=9 * n1)
            b["k"] = [list(_key_bytes(i)) for i in range(16, n_fields + 1)]
            self._vb = b["v"]
        self._n1 = n1

    def encode(self, values) -> bytes:
        """Protobuf bytes of the message with field i+1 = values[i]."""
        self._va[:] = values[: self._n1]
        if self._vb is not None:
            self._vb[:] = values[self._n1:]
        return bytes(self._buf)


_VEC3 = struct.Struct("<BdBdBd")
_QUAT = struct.Struct("<BdBdBdBd")


# translation {x, y, z} and rotation {x, y, z, w} fields of a FrameTransform: 67 bytes, 7 doubles
_POSE_TEMPLATE = np.frombuffer(b"\x22\x1b" + _VEC3.pack(0x09, 0, 0x11, 0, 0x19, 0) + b"\x2a\x24"
                               + _QUAT.pack(0x09, 0, 0x11, 0, 0x19, 0, 0x21, 0), dtype=np.uint8)
_POSE_AT = (np.array([3, 12, 21, 32, 41, 50, 59])[:, None] + np.arange(8)).ravel()
_NANOS: dict[int, bytes] = {}   # nanos -> its Timestamp field bytes (a run repeats the same few)
_VARINT_STARTS = np.array([1, 1 << 7, 1 << 14, 1 << 21, 1 << 28, 1 << 35], dtype=np.int64)   # n ≥ [i]: i+1 bytes


class FrameTransformEncoder:
    """``foxglove.FrameTransform`` bytes for fixed frame ids, written directly (the generated class costs
    ~8 µs per message to fill and serialise; this ~1 µs). Same field numbers as foxglove's schema:
    timestamp 1 {seconds 1, nanos 2}, parent_frame_id 2, child_frame_id 3, translation 4 {x 1, y 2, z 3},
    rotation 5 {x 1, y 2, z 3, w 4}."""

    def __init__(self, parent: str, child: str):
        p, c = parent.encode(), child.encode()
        self._frames = b"\x12" + _varint(len(p)) + p + b"\x1a" + _varint(len(c)) + c

    def encode(self, t_ns: int, translation, rotation) -> bytes:
        sec, nanos = divmod(int(t_ns), 1_000_000_000)
        ts = _NANOS.get(nanos)
        if ts is None:
            if len(_NANOS) > 100_000:
                _NANOS.clear()
            ts = _NANOS[nanos] = b"\x10" + _varint(nanos) if nanos else b""
        if sec:
            ts = b"\x08" + _varint(sec) + ts
        return b"".join((b"\x0a", _varint(len(ts)), ts, self._frames,
                         b"\x22\x1b", _VEC3.pack(0x09, translation[0], 0x11, translation[1], 0x19, translation[2]),
                         b"\x2a\x24", _QUAT.pack(0x09, rotation[0], 0x11, rotation[1], 0x19, rotation[2],
                                                 0x21, rotation[3])))

    def encode_runs(self, times_ns, translations, rotations) -> list[tuple[int, int, np.ndarray]]:
        """``encode`` for k steps, as runs (start, stop, data): data is (stop − start, w) uint8, row i the message
        of step start + i. Steps whose Timestamp has the same seconds and the same nanos varint length have the
        same layout; each run of them is filled by numpy (a few runs per batch: consecutive steps share them).
        translations (k, 3) [m], rotations (k, 4) (qx, qy, qz, qw), times_ns ≥ 0."""
        tr = np.ascontiguousarray(translations, dtype="<f8")
        rot = np.ascontiguousarray(rotations, dtype="<f8")
        k = len(times_ns)
        if tr.shape != (k, 3) or rot.shape != (k, 4):
            raise ValueError(f"expected ({k}, 3) translations and ({k}, 4) rotations")
        if not k:
            return []
        t = np.asarray(times_ns, dtype=np.int64)
        if t.min() < 0:
            raise ValueError("FrameTransform times must be >= 0 ns")
        sec, nanos = np.divmod(t, 1_000_000_000)
        nlen = np.searchsorted(_VARINT_STARTS, nanos, side="right")   # bytes of the nanos varint, 0: field left out
        layout = sec * 8 + nlen
        cuts = (np.flatnonzero(layout[1:] != layout[:-1]) + 1).tolist()
        pose = np.hstack([tr, rot]).view(np.uint8).reshape(k, 56)
        frames = np.frombuffer(self._frames, dtype=np.uint8)
        f, runs = len(frames), []
        for a, b in zip([0, *cuts], [*cuts, k]):
            s, n = int(sec[a]), int(nlen[a])
            sec_field = b"\x08" + _varint(s) if s else b""
            head = b"\x0a" + _SMALL_VARINTS[len(sec_field) + (1 + n if n else 0)] + sec_field + (b"\x10" if n else b"")
            h = len(head)
            data = np.empty((b - a, h + n + f + len(_POSE_TEMPLATE)), dtype=np.uint8)
            data[:, :h] = np.frombuffer(head, dtype=np.uint8)
            ns = nanos[a:b]
            for j in range(n):   # base-128 varint: 7 bits a byte, least significant first, high bit = more follow
                data[:, h + j] = ((ns >> (7 * j)) & 0x7F) | (0x80 if j < n - 1 else 0)
            data[:, h + n:h + n + f] = frames
            tail = data[:, h + n + f:]
            tail[:] = _POSE_TEMPLATE
            tail[:, _POSE_AT] = pose[a:b]
            runs.append((a, b, data))
        return runs

    def encode_rows(self, times_ns, translations, rotations) -> list[bytes]:
        """``encode`` for k steps, one bytes object per step (``encode_runs`` row by row)."""
        return [row.tobytes() for _, _, data in self.encode_runs(times_ns, translations, rotations) for row in data]


def double_message_layout(n_fields: int) -> tuple[bytes, list[int]]:
    """(template, value offsets) of the message of ``file_descriptor`` with n double fields: the bytes with every
    value 0.0, and the byte offset of field i+1's 8 value bytes (keys of 1 byte for fields 1..15, 2 above)."""
    if not 1 <= n_fields <= 2047:
        raise ValueError("a double message has 1..2047 fields")
    out, offsets = bytearray(), []
    for i in range(1, n_fields + 1):
        out += _key_bytes(i)
        offsets.append(len(out))
        out += bytes(8)
    return bytes(out), offsets


@functools.lru_cache(maxsize=256)
def _double_runs_of(n_fields: int) -> tuple[int, tuple]:
    """(message size, ((first field, fields, key bytes, key offset, keys wanted, key dtype), …)) of
    ``double_message_layout(n_fields)``: fields 1..15 have 1-byte keys 9 bytes apart, the rest 2-byte keys 10
    bytes apart."""
    template, offsets = double_message_layout(n_fields)
    want_all = np.frombuffer(template, np.uint8)
    n1 = min(n_fields, 15)
    runs = []
    for start, n, key_bytes in ((0, n1, 1), (n1, n_fields - n1, 2)):
        if n:
            at = offsets[start] - key_bytes
            want = want_all[at + (np.arange(n)[:, None] * (key_bytes + 8) + np.arange(key_bytes))].copy()
            key_type = np.dtype("u1") if key_bytes == 1 else np.dtype("<u2")   # a key as one integer
            runs.append((start, n, key_bytes, at, want.view(key_type).reshape(n), key_type))
    return len(template), tuple(runs)


def double_width(n_fields: int) -> int:
    """Bytes of the message of ``double_message_layout(n_fields)``."""
    return _double_runs_of(n_fields)[0]


def double_values(buf: np.ndarray, first: int, count: int, stride: int, n_fields: int) -> np.ndarray | None:
    """The doubles of ``count`` messages laid out as ``double_message_layout(n_fields)`` (every field present)
    that start at byte ``first`` of ``buf`` (a 1-D uint8 array) and every ``stride`` bytes after it, read through
    strided views (no copy of the messages): a (count, n_fields) float64 array, column-major (each field's
    values contiguous), when every key byte is the layout's, else None. ValueError when the messages do not
    lie inside ``buf``."""
    width, runs = _double_runs_of(n_fields)
    if count and (first < 0 or stride < 1 or first + (count - 1) * stride + width > len(buf)):
        raise ValueError("the messages do not lie inside the buffer")
    out = np.empty((count, n_fields), order="F")
    for start, n, key_bytes, at, want, key_type in runs:
        gap = key_bytes + 8
        keys = np.ndarray((count, n), key_type, buf, first + at, (stride, gap))
        if not (keys == want).all():
            return None
        out[:, start:start + n] = np.ndarray((count, n), "<f8", buf, first + at + key_bytes, (stride, gap))
    return out


class StepEncoder:
    """Encodes consecutive groups of doubles (one message per group, fields 1..n_i) with one numpy scatter of
    every value's 8 bytes into a buffer that holds all groups' keys (any field count: 1- and 2-byte keys)."""

    def __init__(self, group_sizes: list[int]):
        self.sizes = list(group_sizes)
        parts, positions, bounds = [], [], [0]
        for n in self.sizes:
            template, offsets = double_message_layout(n)
            positions += [bounds[-1] + o for o in offsets]
            parts.append(template)
            bounds.append(bounds[-1] + len(template))
        self.layouts = [double_message_layout(n) for n in self.sizes]
        self._buf = bytearray(b"".join(parts))
        self._u8 = np.frombuffer(self._buf, dtype=np.uint8)
        self._index = (np.asarray(positions, dtype=np.intp)[:, None] + np.arange(8)).ravel()
        self._slices = list(zip(bounds[:-1], bounds[1:]))
        self._n = len(positions)

    def encode(self, values) -> list[bytes]:
        """One protobuf message per group; ``values`` holds all groups' values back to back."""
        v = np.ascontiguousarray(values, dtype="<f8")
        if v.shape != (self._n,):
            raise ValueError(f"expected {self._n} values, got shape {v.shape}")
        self._u8[self._index] = v.view(np.uint8)
        blob = bytes(self._buf)
        return [blob[a:b] for a, b in self._slices]
