"""kinesoft.align: sim-to-real domain alignment of a shape estimator to a (real or virtual) hand.

    rec = Recording.load("runs/record/recording.npz")          # or run_record(RecordConfig(...))
    cal = calibrate(rec, estimator)                            # CMA-ES over kappa [F, S, 2], phi [F]
    cal.save("runs/calibrate/calibration.json")
    strain = cal.sensor_model().strain(resistance)             # [.., F, S] ohm -> corrected strain

Never imports the simulator (the virtual devices are imported lazily by run_record / the benchmark only).
"""

from kinesoft.align.calibration import (
    Calibration,
    CalibrationError,
    CalibrationOptions,
    calibrate,
    estimator_ref,
    evaluate_ucd,
    evaluate_vertices,
)
from kinesoft.align.chamfer import place_fingers, ucd_per_frame
from kinesoft.align.record import RecordConfig, RecordReport, record_session, run_record, sign_coverage
from kinesoft.align.recording import Recording, RecordingError
from kinesoft.align.run import CalibrateConfig, plot_convergence, run_calibrate

__all__ = [
    "CalibrateConfig",
    "Calibration",
    "CalibrationError",
    "CalibrationOptions",
    "RecordConfig",
    "RecordReport",
    "Recording",
    "RecordingError",
    "calibrate",
    "estimator_ref",
    "evaluate_ucd",
    "evaluate_vertices",
    "place_fingers",
    "plot_convergence",
    "record_session",
    "run_calibrate",
    "run_record",
    "sign_coverage",
    "ucd_per_frame",
]
