"""Shape-model checkpoints: a directory with `shape.json` (everything needed to rebuild the model) and
`shape.safetensors` (its state dict: learnt weights and buffers).

shape.json (format "kinesoft-shape", format_version 1):
    kind                 model kind ("kinesoft", "deepsoro", "linear", "mlp", "cc", "probe")
    config               the kind's config dataclass as a dict (a config without "mode_input", written before the
                         servo-mode input existed, loads with mode_input=False: the strain-only model it was; one
                         without "mode_split" loads as a single network)
    normaliser           strain_mean/std [S], disp_scale m, rest_centre [3] m, rest_scale m
    rest_vertices        [N, 3] m (finger frame); surface_faces [K, 3]
    n_vertices, n_sensors, n_outputs
    design_hash, design  finger design the model was trained for (FingerDesign.design_hash / to_dict)
    training             summary (data, split, epochs, losses, wall time, ...)
    weights, weights_sha256   the safetensors file and its checksum (detects a torn or swapped file)

Loading needs only this module and the model classes (rebuilt from `kind` + `config`), not the training code.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kinesoft.io import load_checked_safetensors, save_checked_safetensors, to_jsonable
from kinesoft.shape.base import MODEL_KINDS, Normaliser, ShapeModel, config_from_dict
from kinesoft.shape.samples import design_hash_of

FORMAT = "kinesoft-shape"
FORMAT_VERSION = 1
JSON_NAME = "shape.json"
WEIGHTS_NAME = "shape.safetensors"


class CheckpointError(ValueError):
    """A checkpoint file is missing, corrupt, of another format/version, or inconsistent."""


class DesignMismatchError(ValueError):
    """The checkpoint was trained for a different finger design than the one it is used with."""


class PretrainedNotFoundError(FileNotFoundError):
    """No pretrained checkpoint of that name is shipped in kinesoft/assets/shape/."""


def save_checkpoint(model: ShapeModel, path: str | Path, training: dict[str, Any] | None = None) -> Path:
    """Write `path`/shape.json + `path`/shape.safetensors; returns the directory."""
    summary = dict(model.training_summary)
    summary.update(training or {})
    model.training_summary = summary
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": model.kind,
        "config": model.config_dict(),
        "normaliser": model.normaliser.to_dict(),
        "n_vertices": model.n_vertices,
        "n_sensors": model.n_sensors,
        "n_outputs": model.n_outputs,
        "has_correspondence": model.has_correspondence,
        "rest_vertices": np.asarray(model.rest_vertices.cpu(), np.float64).tolist(),
        "surface_faces": np.asarray(model.surface_faces.cpu()).tolist(),
        "design_hash": model.design_hash,
        "design": to_jsonable(model.design),
        "training": to_jsonable(summary),
    }
    return save_checked_safetensors(model, path, JSON_NAME, WEIGHTS_NAME, meta)



def _json_path(path: str | Path) -> Path:
    p = Path(path)
    return p / JSON_NAME if p.is_dir() or p.suffix != ".json" else p


def read_checkpoint_meta(path: str | Path) -> dict[str, Any]:
    """The parsed, validated shape.json of a checkpoint (directory or json path); raises CheckpointError."""
    jp = _json_path(path)
    if not jp.is_file():
        raise CheckpointError(f"{jp}: shape checkpoint file not found")
    try:
        meta = json.loads(jp.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{jp}: corrupt shape checkpoint: not valid JSON ({e})") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{jp}: not a kinesoft shape checkpoint (format {meta.get('format')!r}"
                              f" != {FORMAT!r})" if isinstance(meta, dict) else f"{jp}: not a JSON object")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{jp}: unsupported checkpoint format_version {meta.get('format_version')!r}"
                              f" (this kinesoft reads {FORMAT_VERSION})")
    required = ("kind", "config", "normaliser", "rest_vertices", "surface_faces", "design_hash", "weights",
                "weights_sha256")
    missing = [k for k in required if k not in meta]
    if missing:
        raise CheckpointError(f"{jp}: corrupt shape checkpoint: missing keys {missing}")
    if meta["kind"] not in MODEL_KINDS:
        raise CheckpointError(f"{jp}: unknown model kind {meta['kind']!r} (known: {sorted(MODEL_KINDS)})")
    return meta


def load_estimator(path: str | Path, design: Any = None, device: str | torch.device = "cpu") -> ShapeModel:
    """Rebuild a shape model from a checkpoint directory (or its shape.json) and load its weights.

    design: optional FingerDesign / design dict / samples object / dataset path / design-hash string; when
    given, a checkpoint trained for another finger design raises DesignMismatchError. Corrupt, truncated or
    inconsistent files raise CheckpointError naming the file and the problem. Returns the model in eval mode.
    """
    meta = read_checkpoint_meta(path)
    jp = _json_path(path)
    cls = MODEL_KINDS[meta["kind"]]
    try:
        model = cls(
            rest_vertices=np.asarray(meta["rest_vertices"], np.float64).reshape(-1, 3),
            surface_faces=np.asarray(meta["surface_faces"], np.int64).reshape(-1, 3),
            normaliser=Normaliser.from_dict(meta["normaliser"]),
            config=config_from_dict(cls.config_cls, legacy_config(cls.config_cls, meta["config"])),
            design_hash=str(meta["design_hash"]),
            design=meta.get("design") or {},
        )
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{jp}: corrupt shape checkpoint: cannot rebuild {meta['kind']!r} model ({e})") from e
    load_checked_safetensors(model, jp, meta["weights"], meta["weights_sha256"], CheckpointError, "shape")
    model.training_summary = dict(meta.get("training") or {})
    model.eval()
    model.to(device)
    if design is not None:
        check_design(model, design, source=str(jp))
    return model


def legacy_config(config_cls: type, config: dict[str, Any]) -> dict[str, Any]:
    """The stored config with the defaults of fields added since, that differ from the new default: a config
    with no `mode_input` key comes from before the servo-mode input and was a strain-only model; one with no
    `mode_split` key from before the per-mode branches, and was a single network."""
    names = {f.name for f in dataclasses.fields(config_cls)} if dataclasses.is_dataclass(config_cls) else set()
    if not isinstance(config, dict):
        return config
    for key in LEGACY_FALSE:
        if key in names and key not in config:
            config = {**config, key: False}
    return config


#: Config fields added after checkpoints existed, whose absence means the older behaviour (False).
LEGACY_FALSE = ("mode_input", "mode_split")


def check_design(model: ShapeModel, design: Any, source: str = "model") -> None:
    """Raise DesignMismatchError if `design` (see load_estimator) is not the design the model was trained on.

    For samples objects the vertex count is checked too (same design, different mesh resolution).
    """
    if isinstance(design, (str, Path)) and Path(design).exists():
        from kinesoft.data import open_sim_dataset

        ds = open_sim_dataset(design)
        what, other = f"dataset {design}", str(ds.attrs.get("design_hash", ""))
        n = int(ds.n_vertices)
    else:
        what, other = "the given design", design_hash_of(design)
        rest = getattr(design, "rest_vertices", None)
        n = None if rest is None else int(np.asarray(rest).shape[0])
    if not other:
        raise DesignMismatchError(f"cannot check the finger design of {what}: it has no design hash")
    if other != model.design_hash:
        raise DesignMismatchError(
            f"{source}: shape checkpoint was trained for finger design {model.design_hash!r}, but {what} has "
            f"design {other!r}; retrain the shape model for this design"
        )
    if n is not None and n != model.n_vertices:
        raise DesignMismatchError(
            f"{source}: shape checkpoint has {model.n_vertices} rest vertices but {what} has {n} (same design, "
            "different mesh); retrain for this mesh"
        )


def pretrained_name(variant: str | None = None) -> str:
    """Name of the shipped estimator of an MOE finger variant: "moe" for the default (hollow) finger,
    "moe_<variant>" for another ("moe_solid"). variant None: the default."""
    from kinesoft.hand import FingerDesign

    if FingerDesign.moe(variant).design_hash() == FingerDesign.moe().design_hash():
        return "moe"
    return f"moe_{variant}"


def pretrained_dir(name: str) -> Path:
    """Directory of the packaged checkpoint kinesoft/assets/shape/<name>/ (may not exist)."""
    return Path(str(importlib.resources.files("kinesoft") / "assets" / "shape" / name))


def load_pretrained(name: str = "moe", design: Any = None) -> ShapeModel:
    """Load the checkpoint shipped inside the package; PretrainedNotFoundError if it is not there."""
    d = pretrained_dir(name)
    if not (d / JSON_NAME).is_file():
        root = d.parent
        have = sorted(p.name for p in root.iterdir() if (p / JSON_NAME).is_file()) if root.is_dir() else []
        raise PretrainedNotFoundError(
            f"no pretrained shape model {name!r}: {d / JSON_NAME} is not in this kinesoft installation "
            f"(available: {have or 'none'}). It is produced by training on the simulated MOE dataset "
            "(run_train_shape) and copied into src/kinesoft/assets/shape/<name>/."
        )
    return load_estimator(d, design=design)
