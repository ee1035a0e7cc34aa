"""What every benchmark shares: the datasets and checkpoints it is defined on, and a record of what it ran on.

A benchmark run with no arguments must reproduce its table on a fresh clone. So the training and held-out
datasets are generated here with fixed seeds and cached under `runs/bench/data/` (a rerun reuses them; an
interrupted generation resumes), and the shape models the shape and alignment benchmarks compare are trained
once into `runs/bench/shape/<kind>/` and reused by both. `provenance()` is the block every bench JSON carries:
git commit, machine (cores, CPU, BLAS), library versions, wall time.
"""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DATA_DIR = Path("runs/bench/data")
SHAPE_DIR = Path("runs/bench/shape")


@dataclass(frozen=True)
class BenchDataset:
    """A dataset a benchmark is defined on: generated with `kinesoft simulate` settings (samples, seed) on the
    default MOE finger, whose design name is in the path (a store of the solid finger, the default before
    the hollow one, is not mistaken for it)."""

    name: str
    samples: int
    seed: int

    def path(self, root: Path = DATA_DIR) -> Path:
        from kinesoft.hand import FingerDesign

        return Path(root) / f"{self.name}_{FingerDesign.moe().name}_seed{self.seed}_n{self.samples}.zarr"

    def describe(self, root: Path = DATA_DIR) -> dict[str, Any]:
        return {"name": self.name, "samples": self.samples, "seed": self.seed, "path": str(self.path(root))}


# The shape benchmark's table (issue 3 / 9): 3000 default samples (seed 1) to train on, a held-out store of
# another seed (other trajectories, other materials drawn from the same range) split by mode.
SHAPE_TRAIN = BenchDataset("shape_train", 3000, 1)
SHAPE_TEST = BenchDataset("shape_test", 1000, 101)


def ensure_dataset(ds: BenchDataset, *, root: Path = DATA_DIR, workers: int = 2, progress: bool = True) -> Path:
    """Generate (or finish) the dataset `ds` under root with the default generator settings; returns its path.

    A complete store made with the same settings is reused as it is; a partial one resumes (kinesoft
    simulate's guarantee: the same samples for a seed whatever the interruptions)."""
    from kinesoft.data.generate import SimulateConfig, run_simulate

    path = ds.path(root)
    cfg = SimulateConfig(out=path, samples=ds.samples, seed=ds.seed, workers=workers, progress=progress)
    if _complete(path):
        return path
    print(f"[bench] generating {path} ({ds.samples} samples, seed {ds.seed}, {workers} workers)", file=sys.stderr)
    rep = run_simulate(cfg, quiet=not progress)
    if rep.interrupted:
        raise KeyboardInterrupt
    if not rep.complete:
        raise RuntimeError(f"dataset generation of {path} did not complete ({rep.trajectories_done}/"
                           f"{rep.n_trajectories} trajectories); rerun the benchmark to resume")
    return path


def _complete(path: Path) -> bool:
    if not path.exists():
        return False
    from kinesoft.data.store import DatasetError, open_sim_dataset
    from kinesoft.hand import FingerDesign

    try:
        ds = open_sim_dataset(path)
    except DatasetError:
        return False
    if ds.attrs.get("design_hash") != FingerDesign.moe().design_hash():
        raise DatasetError(f"{path} holds samples of another finger design than the default MOE finger "
                           f"({ds.design.get('name')!r}): move it away and rerun the benchmark to regenerate it")
    return bool(ds.done().all())


def file_hash(path: str | os.PathLike, n: int = 16) -> str | None:
    """Short sha256 of a file's bytes (None if it does not exist)."""
    p = Path(path)
    if not p.is_file():
        return None
    h = hashlib.sha256()
    with p.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:n]


def checkpoint_hash(directory: str | os.PathLike) -> str | None:
    """Hash of a shape/policy checkpoint directory's weights file (shape.safetensors or *.safetensors)."""
    d = Path(directory)
    files = sorted(d.glob("*.safetensors")) if d.is_dir() else [d]
    return file_hash(files[0]) if files else None


def git_commit() -> dict[str, Any]:
    """The source tree's commit and whether it had uncommitted changes (None outside a git checkout)."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    if rev.returncode != 0:
        return {"commit": None, "dirty": None}
    return {"commit": rev.stdout.strip(), "dirty": bool(dirty.stdout.strip())}


def machine() -> dict[str, Any]:
    """Cores available to this process, CPU model, 1-min load average, and the BLAS libraries loaded."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    cpu = platform.processor() or None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    blas = []
    try:
        from threadpoolctl import threadpool_info

        for lib in threadpool_info():
            if lib.get("user_api") == "blas":
                blas.append({k: lib.get(k) for k in ("internal_api", "version", "architecture", "num_threads",
                                                      "filepath")})
    except ImportError:  # pragma: no cover - a dependency
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None  # a shared machine skews timings
    return {"cores": cores, "cpu": cpu, "machine": platform.machine(), "load_1min": load, "blas": blas,
            "env": {k: os.environ[k] for k in ("OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")
                    if k in os.environ}}


def provenance(t_start: float | None = None) -> dict[str, Any]:
    """What a benchmark ran on: git commit, machine, versions, and wall time since t_start (perf_counter)."""
    import numpy
    import scipy

    import kinesoft

    versions = {"kinesoft": kinesoft.__version__, "python": platform.python_version(), "numpy": numpy.__version__,
                "scipy": scipy.__version__}
    try:
        import torch

        versions["torch"] = torch.__version__
    except ImportError:  # pragma: no cover
        pass
    out = {"git": git_commit(), "machine": machine(), "versions": versions,
           "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if t_start is not None:
        out["wall_s"] = round(time.perf_counter() - t_start, 1)
    return out
