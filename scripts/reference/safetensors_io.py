"""Float32 safetensors files read and written without the safetensors package, which the
reference's venv does not have: gpmpc's model files and checkpoints, and update_parity.py's
start file."""
import json
import struct

import numpy as np


def read(path):
    """The file's tensors as float32 numpy arrays by name (its metadata left out)."""
    raw = open(path, "rb").read()
    n = struct.unpack("<Q", raw[:8])[0]
    header, data = json.loads(raw[8:8 + n]), raw[8 + n:]
    return {k: np.frombuffer(data[v["data_offsets"][0]:v["data_offsets"][1]], "<f4").reshape(v["shape"]).copy()
            for k, v in header.items() if k != "__metadata__"}


def write(tensors, path, metadata=None):
    """`tensors` (name → torch tensor) as float32, with `metadata` (str → str) if given."""
    header, blobs, offset = {}, [], 0
    for name, t in tensors.items():
        b = t.detach().float().contiguous().numpy().astype("<f4").tobytes()
        header[name] = {"dtype": "F32", "shape": list(t.shape), "data_offsets": [offset, offset + len(b)]}
        blobs.append(b)
        offset += len(b)
    if metadata:
        header["__metadata__"] = metadata
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)) + h + b"".join(blobs))
