"""The main job and the run directory it writes, rendered and exported again."""

import json

import numpy as np
from typer.testing import CliRunner

from frepd.cli import app

runner = CliRunner()


def test_demo_writes_video_images_stats_and_states(tmp_path):
    out = tmp_path / "demo"
    result = runner.invoke(app, ["demo", "-o", str(out), "--frames", "4", "--width", "64", "--height", "48",
                                 "--iterations", "8", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    for name in ("video.mp4", "stats.json", "stats.jsonl", "states.npz", "object.frep"):
        assert (out / name).stat().st_size > 0, name
    assert len(list((out / "images").glob("frame_*.png"))) == 4
    summary = json.loads((out / "stats.json").read_text())
    assert summary["frames"] == 4 and summary["patches"] == 5856 and summary["perturbations"] == 5856
    lines = [json.loads(line) for line in (out / "stats.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in lines] == [0, 1, 2, 3]
    assert all(len(r["steps"]) == 2 and r["steps"][0]["iterations"] == 8 for r in lines[1:])
    frames = np.load(out / "states.npz")["frames"]
    assert frames.shape == (4, 2930, 3) and frames[-1, :, 1].min() < frames[0, :, 1].min()  # it fell

    gif = tmp_path / "again.gif"
    result = runner.invoke(app, ["render", str(out), "-o", str(gif), "--width", "48", "--height", "36",
                                 "--device", "cpu"])
    assert result.exit_code == 0, result.output
    import imageio.v3 as iio

    assert iio.imread(gif).shape[0] == 4
    usd = tmp_path / "run.usda"
    assert runner.invoke(app, ["export", str(out), "--level", "1", "-o", str(usd)]).exit_code == 0
    assert "timeSamples" in usd.read_text()
