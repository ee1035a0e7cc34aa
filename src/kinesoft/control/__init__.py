"""kinesoft.control: shape-conditioned control of the soft hand (KineSoft paper) and the strain baseline.

    dirs = fit_actuation_directions(hand, estimator, calibration, clock=clock)      # [F, J, 2] + strain Jacobian
    ctl = ShapeController(dirs, hand.servo_limits, estimator=estimator, sensor_model=cal.sensor_model())
    log = run_loop(hand, ctl, target_fn, duration=3.0, clock=clock)                  # 100 Hz

Entry points (typed configs, MOE defaults; the virtual devices are imported lazily inside them):

    from kinesoft.control.track import TrackConfig, run_track                  # kinesoft track
    from kinesoft.control.bench import BenchControlConfig, run_bench_control   # kinesoft bench control

Never imports the simulator: it sees arrays and the `kinesoft.devices` protocols, so the same code drives the
virtual hand and the real one (the virtual devices are imported lazily, by the track/bench entry points only).
"""

from kinesoft.control.clock import Clock, SimulatedClock, WallClock
from kinesoft.control.controllers import (
    ControlOutput,
    ShapeController,
    ShapeControllerConfig,
    StrainControllerConfig,
    StrainTrackingController,
    default_gain_for,
    default_strain_gain_for,
)
from kinesoft.control.directions import (
    ActuationDirections,
    ActuationError,
    DirectionFitConfig,
    actuation_path_for,
    fit_actuation_directions,
    measure_rest_r0,
)
from kinesoft.control.feedback import ShapeFeedback, StrainFeedback, estimate_frame
from kinesoft.control.limits import ServoGuard
from kinesoft.control.loop import LoopLog, run_loop
from kinesoft.control.reference import Reference, TrackResult, record_reference, time_step, track_reference
from kinesoft.control.weights import region_weights, sensitivity_weights, tip_weights, vertex_weights

__all__ = [
    "ActuationDirections",
    "ActuationError",
    "Clock",
    "ControlOutput",
    "DirectionFitConfig",
    "LoopLog",
    "Reference",
    "ServoGuard",
    "ShapeController",
    "ShapeControllerConfig",
    "ShapeFeedback",
    "SimulatedClock",
    "StrainControllerConfig",
    "StrainFeedback",
    "StrainTrackingController",
    "TrackResult",
    "WallClock",
    "actuation_path_for",
    "default_gain_for",
    "default_strain_gain_for",
    "estimate_frame",
    "fit_actuation_directions",
    "measure_rest_r0",
    "record_reference",
    "region_weights",
    "run_loop",
    "sensitivity_weights",
    "time_step",
    "tip_weights",
    "track_reference",
    "vertex_weights",
]
