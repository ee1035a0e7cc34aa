"""Calibration recordings: synchronised resistances and depth-camera point clouds of a hand being deformed.

File format: one .npz (format "kinesoft-recording", format_version 1), arrays

    resistance      [T, F, S] float64 ohm     latest DAQ sample at each camera frame
    timestamps      [T] float64 s             DAQ timestamp of that sample
    point_timestamps[T] float64 s             camera timestamp of the frame
    points          [sum P_t, 3] float32 m    all frames' points, hand frame, concatenated
    point_offsets   [T + 1] int64             frame t is points[point_offsets[t]:point_offsets[t + 1]]
    extrinsics      [T, 4, 4] float64 m       camera -> hand per frame
    r0              [F, S] float64 ohm        rest resistances (from the rest segment before the frames)
    rest_resistance [T0, F, S] float64 ohm    the rest segment itself (R0 can be re-estimated)
    meta            0-d str                   JSON: format, format_version, units, hand (HandDesign.to_dict()),
                                              hand_design_hash, source, and whatever the recorder adds
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "kinesoft-recording"
FORMAT_VERSION = 1
UNITS = {"resistance": "ohm", "timestamps": "s", "points": "m", "extrinsics": "m", "r0": "ohm"}


class RecordingError(ValueError):
    """A recording file is missing, of another format/version, or inconsistent."""


@dataclass
class Recording:
    """Resistances and point clouds of T frames of an F-finger, S-sensor hand.

    resistance: [T, F, S] ohm. timestamps: [T] s (DAQ clock). points: T arrays [P_t, 3] m, hand frame.
    extrinsics: [T, 4, 4] camera -> hand (a single [4, 4] is broadcast). r0: [F, S] ohm.
    rest_resistance: [T0, F, S] ohm (may be empty). point_timestamps: [T] s (defaults to timestamps).
    hand: HandDesign.to_dict() of the nominal hand (mounts without calibration), or None.
    meta: free-form JSON-able provenance (seed, device, ...).
    held: [T] servo mode per frame, 1.0 while the servos held, 0.0 released (what a mode-input shape estimator
    needs), or None when the recorder did not know it.
    """

    resistance: np.ndarray
    timestamps: np.ndarray
    points: list[np.ndarray]
    extrinsics: np.ndarray
    r0: np.ndarray
    rest_resistance: np.ndarray | None = None
    point_timestamps: np.ndarray | None = None
    hand: dict[str, Any] | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    held: np.ndarray | None = None

    def __post_init__(self) -> None:
        r = np.asarray(self.resistance, dtype=np.float64)
        if r.ndim != 3:
            raise RecordingError(f"resistance must be [T, F, S] ohm, got shape {r.shape}")
        t_count = r.shape[0]
        ts = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        if ts.shape != (t_count,):
            raise RecordingError(f"timestamps must be [T] = [{t_count}] s, got shape {ts.shape}")
        if len(self.points) != t_count:
            raise RecordingError(f"points must hold one [P_t, 3] array per frame ({t_count}), got {len(self.points)}")
        pts = [np.asarray(p, dtype=np.float32).reshape(-1, 3) for p in self.points]
        ext = np.asarray(self.extrinsics, dtype=np.float64)
        if ext.shape == (4, 4):
            ext = np.broadcast_to(ext, (t_count, 4, 4)).copy()
        if ext.shape != (t_count, 4, 4):
            raise RecordingError(f"extrinsics must be [T, 4, 4] or [4, 4], got shape {ext.shape}")
        r0 = np.asarray(self.r0, dtype=np.float64)
        if r0.shape != r.shape[1:]:
            raise RecordingError(f"r0 must be [F, S] = {r.shape[1:]} ohm, got shape {r0.shape}")
        rest = (np.zeros((0, *r.shape[1:])) if self.rest_resistance is None
                else np.asarray(self.rest_resistance, dtype=np.float64))
        if rest.ndim != 3 or rest.shape[1:] != r.shape[1:]:
            raise RecordingError(f"rest_resistance must be [T0, F, S], got shape {rest.shape}")
        pts_t = ts if self.point_timestamps is None else np.asarray(self.point_timestamps, np.float64).reshape(-1)
        if pts_t.shape != (t_count,):
            raise RecordingError(f"point_timestamps must be [T] = [{t_count}] s, got shape {pts_t.shape}")
        if self.held is not None:
            held = np.asarray(self.held, dtype=np.float64).reshape(-1)
            if held.shape != (t_count,) or not np.all((held == 0.0) | (held == 1.0)):
                raise RecordingError(f"held must be [T] = [{t_count}] of 0.0 (released) / 1.0 (holding), got "
                                     f"shape {held.shape}")
            self.held = held
        self.resistance, self.timestamps, self.points, self.extrinsics = r, ts, pts, ext
        self.r0, self.rest_resistance, self.point_timestamps = r0, rest, pts_t
        self.meta = dict(self.meta)

    @property
    def n_frames(self) -> int:
        """T."""
        return int(self.resistance.shape[0])

    @property
    def n_fingers(self) -> int:
        """F."""
        return int(self.resistance.shape[1])

    @property
    def n_sensors(self) -> int:
        """S."""
        return int(self.resistance.shape[2])

    def hand_design(self):
        """The nominal kinesoft.hand.HandDesign stored with the recording (None if absent)."""
        if self.hand is None:
            return None
        from kinesoft.hand import HandDesign

        return HandDesign.from_dict(self.hand)

    def subset(self, frames: np.ndarray) -> Recording:
        """The frames with indices (or a [T] mask) `frames`, same r0 and rest segment."""
        idx = np.arange(self.n_frames)[np.asarray(frames)]
        return Recording(resistance=self.resistance[idx], timestamps=self.timestamps[idx],
                         points=[self.points[i] for i in idx], extrinsics=self.extrinsics[idx], r0=self.r0,
                         rest_resistance=self.rest_resistance, point_timestamps=self.point_timestamps[idx],
                         hand=self.hand, meta=self.meta, held=None if self.held is None else self.held[idx])

    # -- persistence -------------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write the .npz (atomically: a crash never leaves a half-written recording). Returns the path."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(path.suffix + ".npz") if path.suffix else path.with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        offsets = np.concatenate([[0], np.cumsum([len(p) for p in self.points])]).astype(np.int64)
        meta = dict(self.meta)
        meta.update(format=FORMAT, format_version=FORMAT_VERSION, units=UNITS, hand=self.hand)
        if self.hand is not None and "hand_design_hash" not in meta:
            meta["hand_design_hash"] = self.hand_design().design_hash()
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(
            tmp, resistance=self.resistance, timestamps=self.timestamps, point_timestamps=self.point_timestamps,
            points=np.concatenate(self.points) if self.points else np.zeros((0, 3), np.float32),
            point_offsets=offsets, extrinsics=self.extrinsics, r0=self.r0, rest_resistance=self.rest_resistance,
            meta=np.array(json.dumps(meta)), **({} if self.held is None else {"held": self.held}),
        )
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> Recording:
        """Read a recording written by `save`; raises RecordingError naming the problem."""
        path = Path(path)
        if not path.is_file():
            raise RecordingError(f"{path}: recording file not found")
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise RecordingError(f"{path}: not a readable .npz recording ({e})") from e
        with z:
            if "meta" not in z.files:
                raise RecordingError(f"{path}: not a kinesoft recording (no meta)")
            meta = json.loads(str(z["meta"]))
            if meta.get("format") != FORMAT:
                raise RecordingError(f"{path}: format {meta.get('format')!r} is not {FORMAT!r}")
            if meta.get("format_version") != FORMAT_VERSION:
                raise RecordingError(f"{path}: recording format_version {meta.get('format_version')!r} is not "
                                     f"supported (this kinesoft reads {FORMAT_VERSION})")
            missing = [k for k in ("resistance", "timestamps", "points", "point_offsets", "extrinsics", "r0")
                       if k not in z.files]
            if missing:
                raise RecordingError(f"{path}: recording lacks arrays {missing}")
            off = z["point_offsets"]
            pts = z["points"]
            if off[-1] != len(pts) or np.any(np.diff(off) < 0):
                raise RecordingError(f"{path}: point_offsets do not match points ({off[-1]} vs {len(pts)})")
            hand = meta.pop("hand", None)
            for k in ("format", "format_version", "units"):
                meta.pop(k, None)
            return cls(resistance=z["resistance"], timestamps=z["timestamps"],
                       points=[pts[off[i]:off[i + 1]] for i in range(len(off) - 1)], extrinsics=z["extrinsics"],
                       r0=z["r0"], rest_resistance=z["rest_resistance"] if "rest_resistance" in z.files else None,
                       point_timestamps=z["point_timestamps"] if "point_timestamps" in z.files else None,
                       hand=hand, meta=meta, held=z["held"] if "held" in z.files else None)
