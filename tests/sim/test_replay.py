"""Replay animations of short ``flightstack sim`` runs: the GIF has the expected frames, pairs closer than required
are drawn red exactly when the logs say so, and ``fly``-layout folders read the same way."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from flightstack.cli import main
from flightstack.config import load_mission, mission_from_dict
from flightstack.sim.replay import ReplayError, load_run, write_replay
from flightstack.sim.run import run_simulation

MISSIONS = Path(__file__).resolve().parents[2] / "missions"


def red_pixels(path: Path) -> list[int]:
    """Per frame, the pixels of the violation colour (pure red; no other artist uses it)."""
    from PIL import Image

    counts = []
    with Image.open(path) as image:
        for k in range(image.n_frames):
            image.seek(k)
            rgb = np.asarray(image.convert("RGB")).astype(int)
            counts.append(int(np.sum((rgb[..., 0] > 200) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60))))
    return counts


@pytest.fixture(scope="module")
def swap_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "two_swap"
    summary = run_simulation(load_mission(MISSIONS / "two_swap.yaml"), out_dir=out, duration_s=5.0, progress=False)
    assert summary["violations"] == 0
    return out


@pytest.fixture(scope="module")
def crash_run(tmp_path_factory) -> tuple[Path, object]:
    """Head-on at 2 m without the barrier: the vehicles fly through each other (a violation)."""
    data = yaml.safe_load((MISSIONS / "two_swap.yaml").read_text())
    data.update(name="head_on_no_barrier", vehicles=[
        {"id": 0, "start_m": [-1.0, 0.0, 1.5], "goal_m": [1.0, 0.0, 1.5]},
        {"id": 1, "start_m": [1.0, 0.0, 1.5], "goal_m": [-1.0, 0.0, 1.5]}])
    data["controller"]["ecbf"] = False
    mission = mission_from_dict(data, base_dir=MISSIONS)
    out = tmp_path_factory.mktemp("sim") / "crash"
    summary = run_simulation(mission, out_dir=out, duration_s=3.0, progress=False)
    assert summary["violations"] > 0
    return out, mission


def closer_than_required(run_dir: Path, times: np.ndarray) -> np.ndarray:
    """Per frame time, whether distances.csv has the pair below its required distance (0.8 m)."""
    with (run_dir / "distances.csv").open() as stream:
        rows = np.array([[float(v) for v in row] for row in list(csv.reader(stream))[1:]])
    k = np.maximum(np.searchsorted(rows[:, 0], times, side="right") - 1, 0)
    return rows[k, 1] < 0.8


def test_a_run_without_violation_has_frames_and_no_red(swap_run, tmp_path):
    run = load_run(swap_run)
    assert run.kind == "sim" and run.mission == "two_swap" and run.vehicle_names == ("v0", "v1")
    np.testing.assert_allclose(run.vehicle_radius_m, [0.2, 0.2])  # inferred from the summary's contact distance
    np.testing.assert_allclose(run.pair_required_m, [0.8])
    assert run.detection_range_quad_m == pytest.approx(3.8945, abs=1e-3)
    assert all(len(t) > 0 for t in run.reference_t_s)
    result = write_replay(run, tmp_path / "swap.gif", fps=5)
    assert result["frames"] == 26 and result["violation_frames"] == 0  # 0..5 s every 0.2 s
    counts = red_pixels(tmp_path / "swap.gif")
    assert len(counts) == 26 and max(counts) == 0


def test_violations_are_drawn_red_exactly_when_the_pair_is_too_close(crash_run, tmp_path):
    run_dir, mission = crash_run
    # Sizes inferred from the summary at the default 10 frames per second, or taken from the mission at 5.
    for given, fps, frames in ((None, 10.0, 31), (mission, 5.0, 16)):
        out = tmp_path / f"crash_{fps:g}.gif"
        result = write_replay(load_run(run_dir, given), out, fps=fps)
        assert result["frames"] == frames  # 3 s of run
        times = result["t_start_s"] + np.arange(frames) * 1.0 / fps  # as write_replay spaces them
        expected = closer_than_required(run_dir, times)
        assert expected.any() and not expected.all()
        red = np.array(red_pixels(out)) > 50
        np.testing.assert_array_equal(red, expected)
        assert result["violation_frames"] == int(expected.sum())


def fly_layout(sim_dir: Path, out: Path) -> Path:
    """The same run laid out as ``flightstack fly`` writes it (emulator/, vehicle<id>/, onboard tables on Unix
    time)."""
    epoch_s = 1_800_000_000.0
    (out / "emulator").mkdir(parents=True)
    for name in ("ground_truth.csv", "distances.csv"):
        shutil.copy(sim_dir / name, out / "emulator" / name)
    (out / "emulator" / "summary.json").write_text(json.dumps({"mocap_epoch_us": int(epoch_s * 1e6)}))
    summary = json.loads((sim_dir / "summary.json").read_text())
    (out / "summary.json").write_text(json.dumps({**summary, "kind": "fly"}))
    for vid in summary["vehicle_ids"]:
        with (sim_dir / f"vehicle_{vid}.csv").open() as stream:
            rows = list(csv.DictReader(stream))
        (out / f"vehicle{vid}").mkdir()
        with (out / f"vehicle{vid}" / f"vehicle_{vid}.csv").open("w", newline="") as stream:
            writer = csv.writer(stream)
            writer.writerow(["t_s", "unix_s", "phase", *[f"ref_pos_{a}_m" for a in "xyz"]])
            for row in rows:
                writer.writerow([row["t_s"], float(row["t_s"]) + epoch_s, "mission",
                                 *[row[f"ref_pos_{a}_m"] for a in "xyz"]])
    return out


def test_fly_run_folders_read_like_sim_ones(crash_run, tmp_path):
    run_dir, _ = crash_run
    sim, fly = load_run(run_dir), load_run(fly_layout(run_dir, tmp_path / "fly"))
    assert (fly.kind, sim.kind) == ("fly", "sim")
    np.testing.assert_allclose(fly.vehicle_pos_m, sim.vehicle_pos_m)
    np.testing.assert_allclose(fly.distances_m, sim.distances_m)
    for a, b in zip(fly.reference_t_s, sim.reference_t_s, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)  # Unix time back on the world clock
    code = main(["replay", str(tmp_path / "fly"), "--fps", "5"])
    assert code == 0 and len(red_pixels(tmp_path / "fly" / "replay.gif")) == 16


def test_errors_are_clear(crash_run, tmp_path):
    run_dir, _ = crash_run
    run = load_run(run_dir)
    with pytest.raises(ReplayError, match=r"use \.gif or \.mp4"):
        write_replay(run, tmp_path / "x.avi")
    if shutil.which("ffmpeg") is None:
        with pytest.raises(ReplayError, match=r"needs ffmpeg.*write a \.gif instead"):
            write_replay(run, tmp_path / "x.mp4")
    with pytest.raises(ReplayError, match="not a run folder"):
        load_run(tmp_path)
