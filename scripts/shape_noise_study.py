"""How much of the tendon-only shape error is strain noise: estimators trained with different strain noise,
scored on the clean held-out set and on it with the DAQ's noise added.

    python scripts/shape_noise_study.py runs/bench/shape/kinesoft runs/bench/shape_noise0/kinesoft ...

Held-out data: `kinesoft bench shape`'s cached seed-101 set (runs/bench/data/), split by mode. Each checkpoint is
scored on clean strains and with Gaussian strain noise of std `--sigma` (default 1e-3, the MOE DAQ's ~0.2 %
resistance noise) averaged over `--repeats` draws. Prints one JSON object: mean vertex error in mm per set.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from kinesoft.shape.checkpoint import load_estimator
from kinesoft.shape.evaluate import evaluate_model, mode_masks
from kinesoft.shape.samples import as_samples, subset
from kinesoft.shape.train import noisy_copy

TEST = Path("runs/bench/data/shape_test_seed101_n1000.zarr")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpts", nargs="+", help="estimator checkpoint directories")
    ap.add_argument("--test", default=str(TEST), help="held-out dataset (zarr)")
    ap.add_argument("--sigma", type=float, default=1e-3, help="strain noise std at test time [-]")
    ap.add_argument("--repeats", type=int, default=3, help="noise draws averaged")
    args = ap.parse_args()
    s = as_samples(args.test)
    sets = {name: subset(s, m) for name, m in mode_masks(s).items()}
    out = {"test": args.test, "sigma": args.sigma, "repeats": args.repeats, "models": {}}
    for ck in args.ckpts:
        model = load_estimator(ck, design=s)
        row = {"trained_strain_noise": (model.training_summary.get("train_config") or {}).get("strain_noise")}
        for name, ss in sets.items():
            clean = evaluate_model(model, ss, ucd_max_frames=1)["vertex_mean_mm"]
            noisy = [evaluate_model(model, noisy_copy(ss, args.sigma, seed), ucd_max_frames=1)["vertex_mean_mm"]
                     for seed in range(args.repeats)]
            row[name] = {"clean_mm": round(float(clean), 4), "noisy_mm": round(float(np.mean(noisy)), 4)}
        out["models"][ck] = row
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
