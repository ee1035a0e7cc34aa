"""File helpers shared by every package that writes results: JSON conversion, atomic writes, stable hashes."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np


def to_jsonable(obj: Any) -> Any:
    """Recursively turn numpy arrays/scalars, tuples and paths into JSON-compatible values."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def json_hash(obj: Any) -> str:
    """Stable short (16 hex) sha256 of a JSON-able object, keys sorted."""
    blob = json.dumps(to_jsonable(obj), sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def write_atomic(path: str | os.PathLike, data: str | bytes) -> Path:
    """Write a file so that a crash or Ctrl-C never leaves half of it: temporary file, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if isinstance(data, str):
        tmp.write_text(data)
    else:
        tmp.write_bytes(data)
    os.replace(tmp, path)
    return path


def read_versioned_json(text: str, fmt: str, version: int | tuple[int, ...], error: type[Exception],
                        what: str) -> dict[str, Any]:
    """Parse a kinesoft JSON file and check its "format" and "format_version" (one version, or a tuple of the
    versions this kinesoft reads); raises `error` naming `what`."""
    versions = (version,) if isinstance(version, int) else tuple(version)
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise error(f"{what} is not valid JSON: {e}") from e
    if not isinstance(d, dict) or d.get("format") != fmt:
        got = d.get("format") if isinstance(d, dict) else None
        raise error(f"not a kinesoft {what} (format {got!r}, expected {fmt!r})")
    if d.get("format_version") not in versions:
        raise error(f"{what} format_version {d.get('format_version')!r} is not supported "
                    f"(this kinesoft reads {' and '.join(map(str, versions))})")
    return d


def save_checked_safetensors(module: Any, out_dir: str | os.PathLike, json_name: str, weights_name: str,
                             meta: dict[str, Any]) -> Path:
    """Write a checkpoint: `module`'s state dict as `out_dir`/weights_name (safetensors), then `meta` plus
    "weights", "weights_sha256", "kinesoft_version", "torch_version" as `out_dir`/json_name. Returns out_dir.

    The weights go first and the JSON naming their checksum last, each atomically: a crash never leaves a
    checkpoint that looks whole (load_checked_safetensors detects a torn or swapped weights file).
    """
    import torch
    from safetensors.torch import save

    import kinesoft

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    blob = save({k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()})
    meta = {**meta, "weights": weights_name, "weights_sha256": hashlib.sha256(blob).hexdigest(),
            "kinesoft_version": kinesoft.__version__, "torch_version": torch.__version__}
    write_atomic(out / weights_name, blob)
    write_atomic(out / json_name, json.dumps(meta, indent=1))
    return out


def load_checked_safetensors(module: Any, json_path: str | os.PathLike, weights_name: str, sha256: str,
                             error: type[Exception], what: str) -> Any:
    """Load the safetensors file a checkpoint JSON names into `module` (a torch.nn.Module), strictly.

    json_path: the checkpoint's JSON; weights_name: the weights file beside it; sha256: the checksum the JSON
    records; what: the checkpoint kind for messages ("shape", "policy"). A missing file, a checksum mismatch
    (torn, modified or swapped file), an unreadable file or weights that do not fit the module raise `error`
    naming the file and the problem. Returns `module`. torch/safetensors are imported here so that
    kinesoft.io stays light for packages that never load weights.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load

    jp = Path(json_path)
    wp = jp.parent / weights_name
    if not wp.is_file():
        raise error(f"{wp}: weights file of {what} checkpoint {jp} not found")
    blob = wp.read_bytes()
    if hashlib.sha256(blob).hexdigest() != sha256:
        raise error(f"{wp}: corrupt {what} checkpoint: weights checksum does not match {jp.name}"
                    " (truncated, modified or from another checkpoint)")
    try:
        state = load(blob)
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise error(f"{wp}: corrupt {what} checkpoint: unreadable safetensors ({e})") from e
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise error(f"{wp}: weights do not match the {what} model described by {jp.name}: {e}") from e
    return module
