"""Save and load nested state (dicts / lists of arrays, tensors and JSON values) without pickle.

Arrays and tensors go into one safetensors file, everything else into a JSON skeleton that references them by key.
Writes are atomic (temporary file, fsync, rename).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file


def _flatten(obj: Any, prefix: str, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, torch.Tensor):
        tensors[prefix] = obj.detach().cpu().clone().contiguous()  # safetensors refuses shared storage
        return {"__tensor__": prefix, "kind": "torch"}
    if isinstance(obj, np.ndarray):
        if obj.dtype == object:
            raise TypeError(f"object arrays cannot be saved ({prefix})")
        tensors[prefix] = torch.from_numpy(obj.copy(order="C"))  # (ascontiguousarray would make 0-d arrays 1-d)
        return {"__tensor__": prefix, "kind": "numpy"}
    if isinstance(obj, dict):
        for k in obj:
            if not isinstance(k, str):
                raise TypeError(f"state keys must be strings, got {k!r} at {prefix or '<root>'}")
        return {"__dict__": {k: _flatten(v, f"{prefix}/{k}", tensors) for k, v in obj.items()}}
    if isinstance(obj, (list, tuple)):
        return [_flatten(v, f"{prefix}/{i}", tensors) for i, v in enumerate(obj)]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot save value of type {type(obj).__name__} at {prefix or '<root>'}")


def _unflatten(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, dict):
        if "__tensor__" in obj:
            t = tensors[obj["__tensor__"]]
            return t.numpy() if obj["kind"] == "numpy" else t
        return {k: _unflatten(v, tensors) for k, v in obj["__dict__"].items()}
    if isinstance(obj, list):
        return [_unflatten(v, tensors) for v in obj]
    return obj


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_state(directory: str | Path, name: str, state: Any) -> None:
    """Write ``DIR/NAME.json`` and ``DIR/NAME.safetensors``."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    skeleton = _flatten(state, "", tensors)
    tmp = d / f"{name}.safetensors.tmp"
    save_file(tensors, str(tmp))
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, d / f"{name}.safetensors")
    _atomic_write_bytes(d / f"{name}.json", json.dumps(skeleton).encode())


def load_state(directory: str | Path, name: str) -> Any:
    d = Path(directory)
    jp, tp = d / f"{name}.json", d / f"{name}.safetensors"
    if not jp.is_file() or not tp.is_file():
        raise FileNotFoundError(f"state {name!r} not found in {d}")
    return _unflatten(json.loads(jp.read_text()), load_file(str(tp)))
