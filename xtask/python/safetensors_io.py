"""The byte-deterministic safetensors writer shared by the fixtures and the trainer's
export."""

from __future__ import annotations

import json

import torch


def save_file(tensors, path, metadata):
    """Byte-deterministic safetensors writer. (safetensors.torch.save_file serialises the
    __metadata__ map in hash order, so two runs give different bytes for equal content.)
    Layout as the safetensors library writes it: header JSON padded with spaces to a
    multiple of 8, tensors ordered by element size (descending) then name, so every tensor
    starts at an offset aligned to its element size."""
    names = sorted(tensors, key=lambda k: (-tensors[k].element_size(), k))
    dtype_names = {torch.float32: "F32", torch.bfloat16: "BF16", torch.float16: "F16",
                   torch.int64: "I64", torch.float64: "F64"}
    header = {"__metadata__": {k: metadata[k] for k in sorted(metadata)}}
    blobs = []
    off = 0
    for k in names:
        tt = tensors[k].detach().contiguous()
        b = tt.reshape(-1).view(torch.uint8).numpy().tobytes()
        header[k] = {"dtype": dtype_names[tt.dtype], "shape": list(tt.shape),
                     "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    hb = json.dumps(header, separators=(",", ":")).encode()
    hb += b" " * ((8 - len(hb) % 8) % 8)
    with open(path, "wb") as f:
        f.write(len(hb).to_bytes(8, "little"))
        f.write(hb)
        for b in blobs:
            f.write(b)
