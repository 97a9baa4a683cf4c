"""Compact storage of sample chunks: numeric arrays as float64 bytes, the rest as JSON.

A chunk is a list of stream samples (``Sample.to_dict()``). The arrays that every sample of
the chunk has (x, y, meas, u, ref, md, predicted_x, predicted_u) are stacked into float64
buffers (None inside them stored as NaN and restored as None); scalars, status, info, poses
and events go into a zlib-compressed JSON header. ``decode(encode(c)) == c`` for JSON-ready
samples.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from typing import Any

import numpy as np

ARRAY_FIELDS = ("x", "y", "meas", "u", "ref", "md", "predicted_x", "predicted_u")
MAGIC = b"MPC1"


def _none_to_nan(v: Any) -> Any:
    if isinstance(v, list):
        return [_none_to_nan(x) for x in v]
    return math.nan if v is None else v


def _nan_to_none(v: Any) -> Any:
    if isinstance(v, list):
        return [_nan_to_none(x) for x in v]
    return None if (isinstance(v, float) and math.isnan(v)) else v


def json_safe(v: Any) -> Any:
    """``v`` with every non-finite float (NaN, inf) replaced by None, as JSON carries it:
    the wire and the store hold strict JSON only (a browser's JSON.parse refuses NaN)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    return v


def dumps(v: Any) -> str:
    """Strict JSON text of ``v``; non-finite floats become null."""
    try:
        return json.dumps(v, allow_nan=False, separators=(",", ":"))
    except ValueError:
        return json.dumps(json_safe(v), allow_nan=False, separators=(",", ":"))


def _all_floats(v: Any) -> bool:
    """True when every leaf is a float or None (ints, bools and strings stay in the JSON part,
    so that they come back as they went in)."""
    if isinstance(v, list):
        return all(_all_floats(x) for x in v)
    return v is None or type(v) is float


def encode(samples: list[dict[str, Any]]) -> bytes:
    arrays: dict[str, tuple[int, list[int]]] = {}
    buffers: list[bytes] = []
    offset = 0
    for name in ARRAY_FIELDS:
        values = [s.get(name) for s in samples]
        if not samples or any(v is None for v in values) or not _all_floats(values):
            continue
        try:
            arr = np.asarray(_none_to_nan(values), dtype=np.float64)
        except ValueError:  # ragged: leave it in the JSON part
            continue
        if arr.ndim != 1 + _depth(values[0]):  # e.g. lists of lists of different depths
            continue
        buf = arr.tobytes()
        arrays[name] = (offset, list(arr.shape))
        buffers.append(buf)
        offset += len(buf)
    meta = [{k: v for k, v in s.items() if k not in arrays} for s in samples]
    return _pack(arrays, meta, buffers)


def _pack(arrays: dict[str, tuple[int, list[int]]], meta: list[dict[str, Any]], buffers: list[bytes]) -> bytes:
    header = zlib.compress(dumps({"arrays": arrays, "meta": meta}).encode())
    return MAGIC + struct.pack("<I", len(header)) + header + b"".join(buffers)


def encode_samples(samples: list[Any]) -> bytes:
    """``encode([s.to_dict() for s in samples])``, decoded alike, from ``solvers.Sample``
    objects: their arrays are stacked as they are (non-finite values stored as NaN, as
    to_dict's None), the rest comes from ``Sample.meta_dict``. A field that some sample
    lacks (no prediction) or whose shape differs between samples goes to the JSON part as
    to_dict gives it."""
    arrays: dict[str, tuple[int, list[int]]] = {}
    buffers: list[bytes] = []
    offset = 0
    for name in ARRAY_FIELDS if samples else ():
        values = [getattr(s, name) for s in samples]
        if any(v is None for v in values):
            continue
        parts = [np.asarray(v, dtype=np.float64) for v in values]
        if len({a.shape for a in parts}) != 1:
            continue
        arr = np.stack(parts)
        if not np.isfinite(arr).all():
            arr = np.where(np.isfinite(arr), arr, np.nan)
        buf = arr.tobytes()
        arrays[name] = (offset, list(arr.shape))
        buffers.append(buf)
        offset += len(buf)
    return _pack(arrays, [s.meta_dict(skip=arrays) for s in samples], buffers)


def from_k(payload: bytes, k: int) -> tuple[bytes, list[int]]:
    """The chunk without its samples before step ``k`` (a retry's overlap), and the indices
    of the samples kept."""
    samples = decode(payload)
    keep = [i for i, x in enumerate(samples) if int(x["k"]) >= k]
    return encode([samples[i] for i in keep]), keep


def _depth(v: Any) -> int:
    d = 0
    while isinstance(v, list):
        if not v:
            return d + 1
        v, d = v[0], d + 1
    return d


def decode(payload: bytes) -> list[dict[str, Any]]:
    if payload[:4] != MAGIC:
        raise ValueError("not a sample chunk")
    (hlen,) = struct.unpack("<I", payload[4:8])
    header = json.loads(zlib.decompress(payload[8 : 8 + hlen]))
    body = memoryview(payload)[8 + hlen :]
    out = [dict(m) for m in header["meta"]]
    for name, (off, shape) in header["arrays"].items():
        count = int(np.prod(shape)) if shape else 1
        arr = np.frombuffer(body[off : off + 8 * count], dtype=np.float64).reshape(shape)
        rows = arr.tolist()
        if np.isnan(arr).any():  # None inside the arrays was stored as NaN
            rows = [_nan_to_none(r) for r in rows]
        for s, row in zip(out, rows, strict=True):
            s[name] = row
    order = ["k", "t", *ARRAY_FIELDS]
    return [{**{k: s[k] for k in order if k in s}, **{k: v for k, v in s.items() if k not in order}} for s in out]
