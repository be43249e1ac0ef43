#!/usr/bin/env python3
"""Averages the online network's weights of several kerb checkpoints into one checkpoint.

    scripts/average_checkpoints.py OUT CHECKPOINT...

Every `online.*` tensor of OUT is the element-wise mean of that tensor in the inputs; every
other tensor (target network, Adam moments) and the metadata are the last input's, with
`kerb.averaged_from` added (the inputs' file names). OUT is for `kerb eval`: a run resumed
from it would continue from the last input's state with other weights, which is not a run.

A post-hoc look at weight averaging (docs/NOTEBOOK.md): the learning curves of the kerb preset
swing by 100-250 validation points between checkpoints 50 episodes apart, and an average of
neighbouring checkpoints may sit in a flatter place than any one of them. Standard library
only (the format is an 8-byte header length, a JSON header, raw little-endian tensors).
"""
import array
import json
import struct
import sys


def read(path):
    """(header, data bytes) of a safetensors file."""
    with open(path, "rb") as f:
        (size,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(size))
        return header, f.read()


def tensor(header, data, name):
    """One F32 tensor of a file as an array of floats."""
    entry = header[name]
    if entry["dtype"] != "F32":
        sys.exit(f"{name}: dtype {entry['dtype']}, only F32 is averaged")
    start, end = entry["data_offsets"]
    values = array.array("f")
    values.frombytes(data[start:end])
    if sys.byteorder != "little":
        values.byteswap()
    return values


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    out, inputs = sys.argv[1], sys.argv[2:]
    files = [read(p) for p in inputs]
    header, data = files[-1]
    data = bytearray(data)
    for name, entry in header.items():
        if not name.startswith("online."):
            continue
        parts = [tensor(h, d, name) for h, d in files]
        if len({len(p) for p in parts}) != 1:
            sys.exit(f"{name}: the checkpoints' shapes differ")
        mean = array.array("f", (sum(v) / len(parts) for v in zip(*parts)))
        if sys.byteorder != "little":
            mean.byteswap()
        start, end = entry["data_offsets"]
        data[start:end] = mean.tobytes()
    metadata = header.setdefault("__metadata__", {})
    metadata["kerb.averaged_from"] = json.dumps([p.rsplit("/", 1)[-1] for p in inputs])
    encoded = json.dumps(header, separators=(",", ":")).encode()
    encoded += b" " * (-len(encoded) % 8)
    with open(out, "wb") as f:
        f.write(struct.pack("<Q", len(encoded)))
        f.write(encoded)
        f.write(data)


if __name__ == "__main__":
    main()
