"""Policy checkpoints: a directory with `policy.json` (how to rebuild the policy: config, observation/action spec,
hand it was trained for, training summary) and `policy.safetensors` (its state dict: the EMA weights, the shape
basis and the min-max normalisers).

policy.json (format "kinesoft-policy", format_version 1):
    config        PolicyConfig as a dict (horizons, network sizes, diffusion settings, workspace box)
    spec          PolicySpec: kind, F, S, N, K, design_hash, frame rate, mounts
    layout        observation / action names, shapes and units (documentation; rebuilt from config + spec)
    training      summary (data, episodes, epochs, losses, wall times, basis error, ...)
    weights, weights_sha256   the safetensors file and its checksum (a torn or swapped file is detected)

Loading needs only this module and the model classes, never the training code, and is independent of the code
layout (no pickles).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from kinesoft.io import load_checked_safetensors, read_versioned_json, save_checked_safetensors, to_jsonable
from kinesoft.policy.model import DiffusionPolicy, PolicyConfig, PolicySpec

FORMAT = "kinesoft-policy"
FORMAT_VERSION = 1
JSON_NAME = "policy.json"
WEIGHTS_NAME = "policy.safetensors"


class PolicyCheckpointError(ValueError):
    """A policy checkpoint is missing, corrupt, of another format or version, or inconsistent."""


class PolicyMismatchError(PolicyCheckpointError):
    """The checkpoint was trained for another hand (finger design, vertex count, fingers or sensors)."""


def config_from_dict(d: dict[str, Any]) -> PolicyConfig:
    """PolicyConfig from its dict; keys unknown to this kinesoft are an error, missing ones take the defaults."""
    fields = {f.name: f for f in dataclasses.fields(PolicyConfig)}
    unknown = set(d) - set(fields)
    if unknown:
        raise PolicyCheckpointError(f"policy config has keys this kinesoft does not know: {sorted(unknown)}")
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    kw.setdefault("shape_state_scale", "component")  # checkpoints before the option were fitted per component
    return PolicyConfig(**kw)


def save_policy(policy: DiffusionPolicy, path: str | Path, training: dict[str, Any] | None = None) -> Path:
    """Write `path`/policy.json + `path`/policy.safetensors; returns the directory."""
    summary = {**policy.training_summary, **(training or {})}
    policy.training_summary = summary
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": to_jsonable(dataclasses.asdict(policy.config)),
        "spec": to_jsonable(policy.spec.to_dict()),
        "layout": to_jsonable(policy.spec.layout(policy.config)),
        "training": to_jsonable(summary),
    }
    return save_checked_safetensors(policy, path, JSON_NAME, WEIGHTS_NAME, meta)


def pretrained_policy_dir(name: str) -> Path:
    """Directory of a policy shipped in the package, kinesoft/assets/policy/<name>/ (named after its task);
    PolicyCheckpointError listing the shipped ones when there is none of that name."""
    import importlib.resources

    root = Path(str(importlib.resources.files("kinesoft") / "assets" / "policy"))
    d = root / name
    if not (d / JSON_NAME).is_file():
        have = sorted(p.name for p in root.iterdir() if (p / JSON_NAME).is_file()) if root.is_dir() else []
        raise PolicyCheckpointError(f"no pretrained policy {name!r} in this kinesoft installation ({d}); shipped: "
                                    f"{have or 'none'}")
    return d


def _json_path(path: str | Path) -> Path:
    p = Path(path)
    return p if p.suffix == ".json" else p / JSON_NAME


def read_policy_meta(path: str | Path) -> dict[str, Any]:
    """The validated policy.json of a checkpoint directory (or the json path); raises PolicyCheckpointError."""
    jp = _json_path(path)
    if not jp.is_file():
        raise PolicyCheckpointError(f"{jp}: policy checkpoint not found")
    try:
        text = jp.read_text()
    except UnicodeDecodeError as e:
        raise PolicyCheckpointError(f"{jp}: corrupt policy checkpoint (not text: {e})") from e
    meta = read_versioned_json(text, FORMAT, FORMAT_VERSION, PolicyCheckpointError, f"policy checkpoint {jp}")
    missing = [k for k in ("config", "spec", "weights", "weights_sha256") if k not in meta]
    if missing:
        raise PolicyCheckpointError(f"{jp}: corrupt policy checkpoint: missing keys {missing}")
    return meta


def load_policy(path: str | Path, *, design_hash: str | None = None, n_vertices: int | None = None,
                n_fingers: int | None = None, n_sensors: int | None = None) -> DiffusionPolicy:
    """Rebuild a policy from a checkpoint directory and load its weights (eval mode, CPU).

    design_hash / n_vertices / n_fingers / n_sensors: the hand and estimator it will run with; any that differ
    from what the policy was trained for raise PolicyMismatchError. A missing, corrupt or unknown-version file
    raises PolicyCheckpointError naming the file and the problem.
    """
    meta = read_policy_meta(path)
    jp = _json_path(path)
    try:
        config = config_from_dict(meta["config"])
        spec = PolicySpec.from_dict(meta["spec"])
        policy = DiffusionPolicy(config, spec)
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, PolicyCheckpointError):
            raise
        raise PolicyCheckpointError(f"{jp}: corrupt policy checkpoint: cannot rebuild the policy ({e})") from e
    check_hand(spec, design_hash=design_hash, n_vertices=n_vertices, n_fingers=n_fingers, n_sensors=n_sensors,
               source=str(jp))
    load_checked_safetensors(policy, jp, meta["weights"], meta["weights_sha256"], PolicyCheckpointError, "policy")
    policy.training_summary = dict(meta.get("training") or {})
    return policy.eval()


def check_hand(spec: PolicySpec, *, design_hash: str | None = None, n_vertices: int | None = None,
               n_fingers: int | None = None, n_sensors: int | None = None, source: str = "policy") -> None:
    """Raise PolicyMismatchError naming the first property of the hand that differs from the policy's spec."""
    checks = [("finger design hash", design_hash, spec.design_hash), ("fingers", n_fingers, spec.n_fingers),
              ("sensors per finger", n_sensors, spec.n_sensors)]
    if spec.kind == "kinesoft":
        checks.append(("estimator vertices per finger", n_vertices, spec.n_vertices))
    for what, have, trained in checks:
        if have is not None and have != trained:
            raise PolicyMismatchError(f"{source}: the {spec.kind} policy was trained for {what} {trained!r}, but "
                                      f"this hand has {have!r}; retrain it on demonstrations of this hand")
