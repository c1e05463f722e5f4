"""Byte-reproducible safetensors writer.

safetensors.torch.save_file serialises `__metadata__` from a hash map, so with more than one metadata key the
header's byte order changes from run to run. This writer emits the same format with a fixed order: header keys
`__metadata__` first (keys sorted), then tensors sorted by (descending element size, name) -- the order
safetensors itself uses, so every tensor's data offset stays aligned to its element size (the header is padded
with spaces to a multiple of 8 bytes).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

_DTYPES = {
    "torch.float64": "F64", "torch.float32": "F32", "torch.float16": "F16", "torch.bfloat16": "BF16",
    "torch.int64": "I64", "torch.int32": "I32", "torch.int16": "I16", "torch.int8": "I8", "torch.uint8": "U8",
    "torch.bool": "BOOL",
}


def save_file_deterministic(tensors: dict, path: Path, metadata: dict[str, str] | None = None) -> None:
    import torch

    order = sorted(tensors, key=lambda k: (-tensors[k].element_size(), k))
    header: dict = {}
    if metadata:
        header["__metadata__"] = {k: str(metadata[k]) for k in sorted(metadata)}
    blobs = []
    offset = 0
    for name in order:
        t = tensors[name].detach().cpu().contiguous()
        data = t.view(torch.uint8).numpy().tobytes() if t.numel() else b""
        header[name] = {"dtype": _DTYPES[str(t.dtype)], "shape": list(t.shape),
                        "data_offsets": [offset, offset + len(data)]}
        offset += len(data)
        blobs.append(data)
    raw = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    raw += b" " * (-len(raw) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(raw)))
        f.write(raw)
        for data in blobs:
            f.write(data)


def check_roundtrip(tensors: dict, path: Path, metadata: dict[str, str] | None = None) -> None:
    """Re-read `path` with the safetensors library and assert it holds exactly `tensors` and `metadata`."""
    import torch
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        assert sorted(f.keys()) == sorted(tensors), "tensor names differ after writing"
        assert (f.metadata() or {}) == (metadata or {}), "metadata differs after writing"
        for k, v in tensors.items():
            got = f.get_tensor(k)
            assert got.dtype == v.dtype and got.shape == v.shape and torch.equal(got, v.cpu()), k
