"""Two weight perturbations of harness safetensors checkpoints, written with the harness's data
digest (data_sha256) so that they load like any checkpoint. Needs numpy only.

  perturb_weights.py average OUT IN...        uniform average of the float tensors (in float64);
                                              integer tensors and the model config must agree
  perturb_weights.py noise IN OUT SHARE SEED  every float tensor t plus N(0, (SHARE std(t))^2),
                                              seeded; one-element tensors kept"""
import hashlib, json, struct, sys
import numpy as np

DTYPES = {"F32": np.float32, "I64": np.int64}

def read(path):
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n)); data = f.read()
    meta = header.pop("__metadata__", {})
    tensors = {}
    for name, v in header.items():
        a, b = v["data_offsets"]
        arr = np.frombuffer(data[a:b], dtype=DTYPES[v["dtype"]]).reshape(v["shape"])
        tensors[name] = (v["dtype"], arr)
    return meta, tensors

def write(path, meta, tensors):
    # The digest the harness checks on load: per tensor in name order, the name's length and
    # bytes, the dtype's name, the rank and dims, the data's length and bytes (u64 LE each).
    h = hashlib.sha256(); header = {}; blobs = []; off = 0
    for name in sorted(tensors):
        dtype, arr = tensors[name]; raw = np.ascontiguousarray(arr).tobytes()
        h.update(struct.pack("<Q", len(name))); h.update(name.encode()); h.update(dtype.encode())
        h.update(struct.pack("<Q", arr.ndim))
        for d in arr.shape:
            h.update(struct.pack("<Q", d))
        h.update(struct.pack("<Q", len(raw))); h.update(raw)
        header[name] = {"dtype": dtype, "shape": list(arr.shape), "data_offsets": [off, off + len(raw)]}
        off += len(raw); blobs.append(raw)
    meta = dict(meta, data_sha256=h.hexdigest())
    hj = json.dumps({"__metadata__": meta, **header}, separators=(",", ":")).encode()
    hj += b" " * (-len(hj) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(hj))); f.write(hj)
        for raw in blobs:
            f.write(raw)

def average(out, inputs):
    loaded = [read(p) for p in inputs]
    meta, first = loaded[0]
    if any(m.get("vima_cfg") != meta.get("vima_cfg") for m, _ in loaded):
        sys.exit("the checkpoints' model configs differ")
    res = {}
    for name, (dtype, arr) in first.items():
        if dtype == "F32":
            mean = sum(t[name][1].astype(np.float64) for _, t in loaded) / len(loaded)
            res[name] = (dtype, mean.astype(np.float32))
        elif all((t[name][1] == arr).all() for _, t in loaded):
            res[name] = (dtype, arr)
        else:
            sys.exit(f"integer tensor {name} differs between the checkpoints")
    write(out, meta, res)

def noise(inp, out, share, seed):
    meta, tensors = read(inp); rng = np.random.default_rng(seed); res = {}
    for name in sorted(tensors):
        dtype, arr = tensors[name]
        if dtype == "F32" and arr.size > 1:
            arr = (arr.astype(np.float64) + rng.normal(0.0, share * float(arr.std()), arr.shape)).astype(np.float32)
        res[name] = (dtype, arr)
    write(out, meta, res)

if __name__ == "__main__":
    cmd, rest = sys.argv[1], sys.argv[2:]
    if cmd == "average":
        average(rest[0], rest[1:])
    elif cmd == "noise":
        noise(rest[0], rest[1], float(rest[2]), int(rest[3]))
    else:
        sys.exit(__doc__)
