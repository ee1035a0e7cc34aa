"""`kinesoft calibrate`: fit a Calibration to a recording for a shape checkpoint; writes JSON and a convergence
plot."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.align.calibration import Calibration, CalibrationError, CalibrationOptions, calibrate
from kinesoft.align.recording import Recording


@dataclass
class CalibrateConfig:
    """Calibrate kappa (2 per sensor) and phi (1 per finger) of a hand for a shape estimator with CMA-ES."""

    recording: Path
    """Recording .npz (from `kinesoft record` or a real session)."""
    estimator: Path
    """Shape checkpoint directory (kinesoft.shape.load_estimator)."""
    out: Path = Path("runs/calibrate/calibration.json")
    """Calibration JSON to write."""
    png: Path | None = None
    """Convergence plot (default: next to --out, convergence.png)."""
    options: CalibrationOptions = field(default_factory=CalibrationOptions)
    """CMA-ES settings."""
    progress: bool = True
    view: bool = False
    """Show the calibration live in the browser (viser; kinesoft.view): estimated meshes on the camera cloud."""
    view_port: int = 8080


def plot_convergence(cal: Calibration, path: Path, trace: np.ndarray | None = None) -> Path:
    """Loss per generation (best, median; log scale) and, if given, the search mean's kappa / phi trace
    [G, D]; writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = cal.report.get("history", {})
    fig, axes = plt.subplots(1, 2 if trace is not None else 1, figsize=(11 if trace is not None else 6, 4),
                             squeeze=False)
    ax = axes[0, 0]
    g = np.arange(1, len(h.get("best", [])) + 1)
    ax.semilogy(g, h.get("best", []), label="best of generation")
    ax.semilogy(g, h.get("median", []), label="median of generation", alpha=0.7)
    ax.set_xlabel("generation")
    unit = cal.report.get("loss_unit", "mm")
    ax.set_ylabel("mean squared distance [mm$^2$]" if unit == "mm^2" else "mean distance [mm]")
    ax.set_title(f"UCD {cal.report.get('ucd_initial_mm', float('nan')):.3f} -> "
                 f"{cal.report.get('ucd_final_mm', float('nan')):.3f} mm")
    ax.legend()
    if trace is not None:
        f_count, s_count = cal.kappa.shape[:2]
        per = trace.shape[1] // f_count
        ax2 = axes[0, 1]
        for f in range(f_count):
            blk = trace[:, f * per:(f + 1) * per]
            ax2.plot(np.exp(blk[:, : 2 * s_count]), color=f"C{f}", lw=0.8)
        ax2.set_xlabel("generation")
        ax2.set_ylabel("kappa (search mean), colour = finger")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_calibrate(cfg: CalibrateConfig) -> Calibration:
    """Load the recording and checkpoint, calibrate, write cfg.out (JSON) and the convergence PNG."""
    import torch

    from kinesoft.shape import load_estimator

    torch.set_num_threads(1)
    rec = Recording.load(cfg.recording)
    hand = rec.hand_design()
    if hand is None:
        raise CalibrationError(f"{cfg.recording}: the recording does not say which hand it is (no hand design)")
    estimator = load_estimator(cfg.estimator, design=hand.fingers[0])
    trace: list[np.ndarray] = []
    view = show = None
    if cfg.view:  # the view sits on top of align: imported only when asked for
        from kinesoft.view.hooks import calibration_view

        view, show = calibration_view(rec, estimator, hand, cfg.options.fit_phi, port=cfg.view_port)

    def keep(gen: int, mean: np.ndarray, loss: float) -> None:
        trace.append(mean)
        if show is not None:
            show(gen, mean, loss)

    try:
        cal = calibrate(rec, estimator, hand=hand, options=cfg.options, checkpoint=cfg.estimator,
                        progress=cfg.progress, callback=keep)
    finally:
        if view is not None:
            view.close()
    cal.report["recording"] = str(cfg.recording)
    cal.save(cfg.out)
    png = cfg.png if cfg.png is not None else Path(cfg.out).with_name("convergence.png")
    plot_convergence(cal, png, np.asarray(trace) if trace else None)
    cal.report["png"] = str(png)
    return cal


def summary(cal: Calibration) -> dict[str, Any]:
    """A short JSON-able summary for printing."""
    r = cal.report
    return {"kappa_range": [float(cal.kappa.min()), float(cal.kappa.max())],
            "phi_deg": np.degrees(cal.phi).round(3).tolist(), "ucd_initial_mm": r.get("ucd_initial_mm"),
            "ucd_final_mm": r.get("ucd_final_mm"), "generations": r.get("generations"), "wall_s": r.get("wall_s")}
