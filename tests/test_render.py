"""Rendering: layout PNG (with robot, workers, trajectories, FoV), gallery, grid map, episode GIF, the CLI."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from PIL import Image

from envs import render
from envs import site_layout as sl
from jaxnav import maps
from jaxnav.cli import main

CONFIG = sl.SiteLayoutConfig(grid_resolution=0.25)  # as in tests/test_site_layout.py: the compile is shared
BATCH = 6


@pytest.fixture(scope="module")
def layouts():
    params = sl.stack_params([sl.make_params(num_tall=30, num_low=34)] * BATCH)
    return jax.device_get(sl.generate_layouts(jax.random.PRNGKey(11), BATCH, params, CONFIG, True, True))


def is_png(path):
    return path.stat().st_size > 1000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_layout_png_with_agents(tmp_path, layouts):
    layout = sl.unbatch(layouts, 0)
    robot = np.asarray(layout.bench_access)
    workers = np.asarray(layout.zone_centers[:2])
    path = tmp_path / "layout.png"
    fig = render.render_layout(
        layout,
        path,
        title="test",
        robot=robot,
        robot_heading=0.5,
        workers=workers,
        worker_radius=[0.3, 0.5],
        fov=(np.deg2rad(120), 5.0),
        trajectories=[np.stack([robot, workers[0]]), workers],
    )
    assert is_png(path)
    with Image.open(path) as image:
        assert image.size[0] >= 500
    assert len(fig.axes) == 1


def test_gallery_and_grid_map(tmp_path, layouts):
    path = tmp_path / "gallery.png"
    render.render_gallery(layouts, path, ncols=3, titles=[str(i) for i in range(BATCH)])
    assert is_png(path)
    with pytest.raises(ValueError, match="batched"):
        render.render_gallery(sl.unbatch(layouts, 0))
    with pytest.raises(ValueError, match="index it first"):
        render.render_layout(layouts)
    grid_path = tmp_path / "map.png"
    render.render_grid_map(maps.read_ros_map(maps.example_map_path()), grid_path, title="example")
    assert is_png(grid_path)


def test_episode_gif(tmp_path, layouts):
    layout = sl.unbatch(layouts, 1)
    steps = 6
    start, goal = np.asarray(layout.bench_access), np.asarray(layout.zone_access[0])
    robot = start + np.linspace(0, 1, steps)[:, None] * (goal - start)
    workers = np.asarray(layout.zone_centers[:2])[None] + np.linspace(0, 1, steps)[:, None, None] * [0.5, 0.0]
    path = render.save_episode_gif(
        layout,
        robot,
        tmp_path / "episode.gif",
        worker_positions=workers,
        worker_mask=[True, False],
        fov=(np.deg2rad(100), 4.0),
        fps=5,
    )
    assert path.read_bytes()[:6] == b"GIF89a"
    with Image.open(path) as gif:
        assert gif.n_frames == steps
    with pytest.raises(ValueError, match="robot_positions"):
        render.save_episode_gif(layout, robot[:, :1], tmp_path / "bad.gif")
    with pytest.raises(ValueError, match="worker_positions"):
        render.save_episode_gif(layout, robot, tmp_path / "bad.gif", worker_positions=workers[:3])


def test_cli_render_gallery_and_errors(tmp_path, capsys):
    path = tmp_path / "gallery.png"
    # Same config, count and params shapes as the fixture above: no new compilation.
    assert (
        main(
            [
                "render",
                "layout",
                "--seed",
                "3",
                "--gallery",
                str(BATCH),
                "--out",
                str(path),
                "config.grid_resolution=0.25",
                "num_tall=30",
                "num_low=34",
            ]
        )
        == 0
    )
    assert is_png(path) and "6 feasible" in capsys.readouterr().out
    assert main(["render", "layout", "--out", str(path), "num_trees=3"]) == 2
    assert "num_trees" in capsys.readouterr().err
    assert main(["render", "layout", "--out", str(path), "config.max_zones=0"]) == 2
    assert "max_zones" in capsys.readouterr().err
    assert main(["render", "layout", "--out", str(path), "--gallery", "0"]) == 2
