"""The `kinesoft` command line: help for every subcommand, parsing, errors, the console script."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from kinesoft import cli
from kinesoft.bench.sim import BenchSimConfig
from kinesoft.data import SimulateConfig
from kinesoft.demo import DemoConfig

SUBCOMMANDS = [[], ["simulate"], ["train-shape"], ["eval-shape"], ["record"], ["calibrate"], ["track"], ["bench"],
               ["bench", "sim"], ["bench", "shape"], ["bench", "align"], ["bench", "control"], ["bench", "world"],
               ["train-policy"], ["hand"], ["hand", "check"], ["tasks"], ["view"], ["teach"], ["reachable"],
               ["demo"], ["info"]]


@pytest.mark.parametrize("words", SUBCOMMANDS, ids=lambda w: " ".join(w) or "kinesoft")
def test_help_works_for_every_subcommand(words, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([*words, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "usage: kinesoft" in out
    if words == ["simulate"]:
        for flag in ("--out", "--samples", "--workers", "--seed", "--steps-per-trajectory", "--element-size"):
            assert flag in out
    if words == ["bench"]:
        assert "sim" in out


def test_parse_builds_typed_configs(tmp_path):
    c = cli.parse(["simulate", "--out", str(tmp_path / "d.zarr"), "--samples", "50", "--workers", "1",
                   "--seed", "3", "--element-size", "0.008"])
    assert c == SimulateConfig(out=tmp_path / "d.zarr", samples=50, workers=1, seed=3, element_size=0.008)
    assert cli.parse(["bench", "sim", "--workers", "1"]) == BenchSimConfig(workers=1)
    assert cli.parse(["bench", "sim", "--variant", "hollow"]) == BenchSimConfig(variant="hollow")
    assert cli.parse(["demo", "--out", str(tmp_path)]) == DemoConfig(out=tmp_path)
    assert cli.parse(["info", "--no-mesh"]) == cli.InfoConfig(mesh=False)


def test_bad_usage_exits_nonzero(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["simulate"])  # --out is required
    assert e.value.code != 0
    with pytest.raises(SystemExit) as e:
        cli.main(["simulate", "--out", "x", "--samples", "many"])
    assert e.value.code != 0
    with pytest.raises(SystemExit) as e:
        cli.main(["frobnicate"])
    assert e.value.code != 0


def test_errors_are_reported_not_raised(tmp_path, capsys):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("not a dataset")
    assert cli.main(["simulate", "--out", str(foreign), "--samples", "2"]) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert "kinesoft: error:" in err and "not a zarr v3 store" in err
    assert cli.main(["simulate", "--out", str(tmp_path / "x.zarr"), "--samples", "0"]) == cli.EXIT_USAGE
    assert "samples must be >= 1" in capsys.readouterr().err


def test_info_prints_json(capsys):
    assert cli.main(["info", "--no-mesh"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["hand"]["fingers"] == 3
    assert info["hand"]["sensors_per_finger"] == 4 and info["hand"]["tendons_per_finger"] == 4
    assert "superlu" in info["solver_backends"]


def test_console_script_is_installed():
    exe = Path(sys.executable).parent / "kinesoft"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "kinesoft.cli"]
    p = subprocess.run([*cmd, "bench", "sim", "--help"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "usage: kinesoft bench sim" in p.stdout


def test_demo_writes_dataset_figure_and_summary(tmp_path, capsys):
    out = tmp_path / "demo"
    code = cli.main(["demo", "--out", str(out), "--element-size", "0.01", "--trajectories", "1",
                     "--steps-per-trajectory", "2", "--workers", "0", "--no-progress", "--no-calibration",
                     "--demonstration-time-limit", "0.5", "--policy-time-limit", "0.3"])
    assert code == 0
    printed = capsys.readouterr().out
    png, summary = out / "hand.png", out / "summary.json"
    assert str(png) in printed and str(out / "sim.zarr") in printed
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    info = json.loads(summary.read_text())
    assert info["fingers"] == 3 and len(info["shown"]) == 3 and info["samples"] == 2
    from kinesoft.data import load_samples

    assert len(load_samples(out / "sim.zarr")) == 2 - info["dropped"]
    # Stage 2: the pretrained estimator reconstructed the virtual hand from its resistances.
    est = info["shape_estimation"]
    assert (out / "shape_estimate.png").stat().st_size > 20_000
    assert len(est["uncalibrated"]) == 3 and "calibrated" not in est
    for row in est["uncalibrated"]:
        assert len(row["vertex_error_mm"]) == 3 and all(0 < e < 20 for e in row["vertex_error_mm"])
        assert all(d > 1.0 for d in row["true_displacement_mm"])  # the poses really deform the fingers
    # Last stages: one scripted demonstration recorded and drawn, one trial of the shipped policy with its filmstrip
    # (time limits cut short here: what is checked is that they run end to end, not that they succeed).
    demo, pol = info["demonstration"], info["policy"]
    assert demo["frames"] >= 5 and Path(demo["figure"]).stat().st_size > 10_000
    assert pol["task"] == "lid_flick" and pol["frames"] >= 3 and Path(pol["figure"]).stat().st_size > 10_000
    assert pol["sim_time_s"] > 0.25 and "reason" in pol
