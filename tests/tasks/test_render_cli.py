"""Rendering, video files and the CLI commands."""

import json

import imageio.v3 as iio
import numpy as np
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.tasks.camera import Camera
from doughlab.tasks.configs import load_config
from doughlab.tasks.render import render_frame, write_video
from doughlab.tasks.scene import dough_particles

runner = CliRunner()


def test_render_frame_draws_dough_where_it_projects():
    cfg = load_config("train-062")
    x = dough_particles(cfg, 500)
    img = render_frame(x, cfg, size=128)
    empty = render_frame(x[:0].reshape(0, 3), None, size=128)
    px, _ = Camera.oblique().to_pixels(cfg.dough_center[None], 128)
    c, r = int(px[0, 0]), int(px[0, 1])
    assert img.shape == (128, 128, 3)
    assert not np.array_equal(img[r, c], empty[r, c])  # dough colour at the dough's centre pixel
    assert (img[..., 0].astype(int) - img[..., 2] > 60).sum() > 20  # red target outline / dough present


def test_write_video_mp4_and_gif(tmp_path):
    frames = [np.full((64, 64, 3), 20 * i, np.uint8) for i in range(5)]
    mp4 = write_video(frames, tmp_path / "a.mp4", fps=5)
    gif = write_video(frames, tmp_path / "a.gif", fps=5)
    assert mp4.suffix == ".mp4" and gif.suffix == ".gif"
    assert iio.imread(gif, index=None).shape[0] == 5
    assert len(list(iio.imiter(mp4))) == 5


def test_cli_configs_list_json():
    res = runner.invoke(app, ["configs", "list", "--split", "heldout", "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    assert len(data) == 10 and data[0]["name"] == "heldout-00"
    res = runner.invoke(app, ["configs", "list", "--split", "train"])
    assert res.exit_code == 0 and "train-124" in res.output
    res = runner.invoke(app, ["configs", "list", "--split", "test"])
    assert res.exit_code != 0 and "split" in res.output


def test_cli_render_writes_video(tmp_path):
    acts = tmp_path / "a.npy"
    np.save(acts, np.zeros((4, 3)))
    out = tmp_path / "v.gif"
    res = runner.invoke(app, ["render", "--config", "train-003", "--actions", str(acts), "--out", str(out),
                              "--preset", "tiny", "--size", "64"])
    assert res.exit_code == 0, res.output
    assert iio.imread(out, index=None).shape[0] == 5  # initial frame + 4 steps
    bad = tmp_path / "c.json"
    bad.write_text(json.dumps({**load_config("train-003").to_dict(), "volume": -1}))
    res = runner.invoke(app, ["render", "--config", str(bad), "--out", str(out), "--preset", "tiny"])
    assert res.exit_code == 2 and "volume" in res.output
