"""`kinesoft bench shape` with no arguments: the shape-estimation table on its own fixed-seed datasets.

The comparison itself is `kinesoft.shape.evaluate.run_bench_shape` (shape never imports the simulator);
this front generates the datasets it is defined on when they are missing (cached under runs/bench/data) and
adds what the run was made on to the JSON.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

from kinesoft.bench.common import SHAPE_TEST, SHAPE_TRAIN, checkpoint_hash, ensure_dataset, provenance
from kinesoft.shape.evaluate import PROBE_PER_MODE, BenchShapeConfig, run_bench_shape


def run_bench_shape_default(cfg: BenchShapeConfig) -> dict[str, Any]:
    """run_bench_shape on cfg, with the benchmark's own datasets when cfg names none; JSON-able report."""
    t0 = time.perf_counter()
    datasets: dict[str, Any] = {}
    if not cfg.data:
        if cfg.test or cfg.test_tendon or cfg.test_push or cfg.test_kinesthetic:
            raise ValueError("held-out sets given without --data: give the training set too, or neither")
        train = ensure_dataset(SHAPE_TRAIN, workers=cfg.data_workers)
        test = ensure_dataset(SHAPE_TEST, workers=cfg.data_workers)
        cfg = replace(cfg, data=str(train), test=str(test))
        datasets = {"train": SHAPE_TRAIN.describe(), "test": SHAPE_TEST.describe()}
    report = run_bench_shape(cfg)
    report.pop("table", None)  # stderr has it; stdout stays one compact JSON object
    report["benchmark"] = "shape"
    report["datasets"] = datasets or {"train": cfg.data, "test": cfg.test or None}
    report["checkpoints"] = {k: {"path": f"{cfg.out}/{k}", "hash": checkpoint_hash(f"{cfg.out}/{k}")}
                             for k in cfg.models if k != PROBE_PER_MODE}
    for set_name in report["results"].get(PROBE_PER_MODE, {}):  # one probe per mode, in a directory each
        d = f"{cfg.out}/{PROBE_PER_MODE}/{set_name}"
        report["checkpoints"][f"{PROBE_PER_MODE}/{set_name}"] = {"path": d, "hash": checkpoint_hash(d)}
    report["provenance"] = provenance(t0)
    return report


def ensure_shape_models(kinds: tuple[str, ...], cfg: BenchShapeConfig | None = None) -> dict[str, Any]:
    """Checkpoint directories of the shape benchmark's models `kinds`, training the missing ones.

    A checkpoint under cfg.out (runs/bench/shape/<kind>) made by `kinesoft bench shape` is reused when it
    loads and was trained for the current default finger design; the missing or stale ones are trained by
    the shape benchmark itself (same datasets, same split, same stopping rule), restricted to those kinds.
    Returns {kind: Path}.
    """
    from pathlib import Path

    from kinesoft.hand import FingerDesign
    from kinesoft.shape.checkpoint import CheckpointError, DesignMismatchError, check_design, load_estimator

    cfg = cfg or BenchShapeConfig()
    design = FingerDesign.moe()
    paths = {k: Path(cfg.out) / k for k in kinds}
    missing = []
    for k, p in paths.items():
        try:
            check_design(load_estimator(p), design, source=str(p))
        except (CheckpointError, DesignMismatchError, FileNotFoundError, OSError):
            missing.append(k)
    if missing:
        import sys

        print(f"[bench] training the shape models it lacks: {', '.join(missing)} (into {cfg.out}/)", file=sys.stderr)
        run_bench_shape_default(replace(cfg, models=tuple(missing)))
    return paths
