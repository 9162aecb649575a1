"""Real maps: ROS map_server round trip and orientation, PNG / P2 / negate / yaw, point-cloud height-band
projection on synthetic clouds (PCD and PLY), malformed files, flood fill, the example map, the CLI."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from jaxnav import maps
from jaxnav.cli import main

flood_fill = jax.jit(maps.flood_fill)


# ---------------------------------------------------------------------------------------------
# ROS maps.


def known_grid():
    """30 x 40 cells at 0.05 m, origin (-3.2, 1.5): a few occupied cells, an unknown patch."""
    occupied = np.zeros((30, 40), bool)
    occupied[2, 5] = True  # near the bottom (low y), left
    occupied[25, 30:38] = True  # a wall near the top
    occupied[:, 0] = True
    unknown = np.zeros_like(occupied)
    unknown[10:14, 20:24] = True
    return maps.GridMap(occupied, unknown, 0.05, (-3.2, 1.5), "known")


def test_ros_round_trip_and_orientation(tmp_path):
    grid = known_grid()
    yaml_path, pgm_path = maps.write_ros_map(grid, tmp_path / "site.yaml")
    back = maps.read_ros_map(yaml_path)
    assert np.array_equal(back.occupied, grid.occupied) and np.array_equal(back.unknown, grid.unknown)
    assert back.resolution == 0.05 and back.origin == (-3.2, 1.5)
    # A known occupied world point maps to the right cell (row 2 = third row from the *bottom*).
    point = (-3.2 + 5.5 * 0.05, 1.5 + 2.5 * 0.05)
    row, col = back.world_to_cell(point)
    assert (row, col) == (2, 5) and back.occupied[row, col]
    assert not back.occupied[back.world_to_cell((point[0] + 0.05, point[1]))]
    # In the image, ROS's row 0 is the top of the map: our row 2 is image row H - 1 - 2.
    pixels, maxval = maps.read_pgm(pgm_path)
    assert maxval == 255 and pixels.shape == (30, 40)
    assert pixels[27, 5] == maps.ROS_OCCUPIED and pixels[2, 5] == maps.ROS_FREE
    assert pixels[30 - 1 - 11, 21] == maps.ROS_UNKNOWN
    # The OccupancyGrid treats unknown as occupied and keeps the frame.
    occ = back.to_occupancy_grid()
    assert np.array_equal(np.asarray(occ.occupied), grid.occupied | grid.unknown)
    np.testing.assert_allclose(np.asarray(occ.origin), [-3.2, 1.5])
    again = maps.GridMap.from_occupancy_grid(occ)
    assert np.array_equal(again.occupied, grid.blocked)


def test_png_ascii_pgm_negate_and_scale(tmp_path):
    from PIL import Image

    image = np.full((4, 6), 255, np.uint8)  # white = free
    image[0, 0] = 0  # top-left black: occupied, at the highest row
    image[3, 5] = 128  # between the thresholds: unknown
    Image.fromarray(image).save(tmp_path / "m.png")
    (tmp_path / "m.yaml").write_text("image: m.png\nresolution: 0.1\norigin: [1.0, 2.0, 0.0]\n")
    grid = maps.read_ros_map(tmp_path / "m.yaml")
    assert grid.occupied[3, 0] and grid.occupied.sum() == 1
    assert grid.unknown[0, 5] and grid.unknown.sum() == 1
    # negate: black is free, white occupied.
    (tmp_path / "n.yaml").write_text("image: m.png\nresolution: 0.1\norigin: [1.0, 2.0, 0.0]\nnegate: 1\n")
    negated = maps.read_ros_map(tmp_path / "n.yaml")
    assert not negated.occupied[3, 0] and negated.occupied.sum() == 4 * 6 - 2
    # ASCII P2 PGM with a comment, same picture.
    text = "P2\n# a comment\n6 4\n255\n" + "\n".join(" ".join(map(str, r)) for r in image) + "\n"
    (tmp_path / "a.pgm").write_text(text)
    (tmp_path / "a.yaml").write_text("image: a.pgm\nresolution: 0.1\norigin: [1.0, 2.0, 0.0]\nmode: scale\n")
    ascii_grid = maps.read_ros_map(tmp_path / "a.yaml")
    assert np.array_equal(ascii_grid.occupied, grid.occupied) and np.array_equal(ascii_grid.unknown, grid.unknown)


def test_yaw_is_honoured_by_resampling(tmp_path):
    occupied = np.zeros((4, 6), bool)
    occupied[0, 5] = True  # map-frame cell centre (5.5, 0.5) * res
    grid = maps.GridMap(occupied, np.zeros_like(occupied), 0.5, (0.0, 0.0))
    maps.write_ros_map(grid, tmp_path / "r.yaml")
    text = (tmp_path / "r.yaml").read_text().replace("0.0, 0.0, 0.0]", f"0.0, 0.0, {math.pi / 2}]")
    (tmp_path / "r.yaml").write_text(text)
    rotated = maps.read_ros_map(tmp_path / "r.yaml")
    assert rotated.shape == (6, 4)
    # Rotating by +90 degrees about the origin sends map (x, y) to world (-y, x).
    row, col = rotated.world_to_cell((-0.5 * 0.5, 5.5 * 0.5))
    assert rotated.occupied[row, col] and rotated.occupied.sum() == 1
    assert rotated.unknown.sum() == 0


@pytest.mark.parametrize(
    "yaml_text, problem",
    [
        ("resolution: 0.05\norigin: [0, 0, 0]\n", "missing required keys ['image']"),
        ("image: m.pgm\nresolution: -1\norigin: [0, 0, 0]\n", "bad 'resolution'"),
        ("image: m.pgm\nresolution: abc\norigin: [0, 0, 0]\n", "'resolution' must be a number"),
        ("image: m.pgm\nresolution: 0.05\norigin: [0, 0]\nfree_thresh: 0.9\n", "free_thresh"),
        ("image: m.pgm\nresolution: 0.05\norigin: 7\n", "'origin' must be a list"),
        ("image: m.pgm\nresolution: 0.05\norigin: [0, .nan, 0]\n", "must be finite"),
        ("image: nothere.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", "image file missing"),
        ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nmode: fancy\n", "'mode'"),
        ("- just\n- a list\n", "must be a mapping"),
        ("image: [unclosed\n", "not valid YAML"),
    ],
)
def test_malformed_ros_maps_name_the_file(tmp_path, yaml_text, problem):
    maps.write_pgm(tmp_path / "m.pgm", np.full((3, 4), 254, np.uint8))
    path = tmp_path / "bad.yaml"
    path.write_text(yaml_text)
    with pytest.raises(ValueError) as error:
        maps.read_ros_map(path)
    assert str(path) in str(error.value) and problem in str(error.value)


def test_malformed_images_name_the_file(tmp_path):
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    (tmp_path / "m.pgm").write_bytes(b"P5\n10 10\n255\n" + bytes(50))  # header says 100 pixels
    with pytest.raises(ValueError, match=r"m\.pgm: size mismatch"):
        maps.read_ros_map(tmp_path / "m.yaml")
    (tmp_path / "m.pgm").write_bytes(b"P5\n10")
    with pytest.raises(ValueError, match=r"m\.pgm: truncated PGM header"):
        maps.read_ros_map(tmp_path / "m.yaml")
    (tmp_path / "m.pgm").write_bytes(b"P6\n1 1\n255\n\x00\x00\x00")
    with pytest.raises(ValueError, match=r"m\.pgm: not a PGM"):
        maps.read_ros_map(tmp_path / "m.yaml")
    with pytest.raises(ValueError, match="nothing.yaml: cannot read"):
        maps.read_ros_map(tmp_path / "nothing.yaml")


# ---------------------------------------------------------------------------------------------
# Point clouds.

FLOOR_Z = 0.3
RES = 0.05


def synthetic_cloud(seed=0):
    """A 6 m x 4 m floor at z = 0.3 with: a 10 cm box, a tall column, an overhead beam, a hole with
    returns from below, a 4 cm cable (below the 8 cm band), plus sensor noise."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(0.0, 6.0, 0.02), np.arange(0.0, 4.0, 0.02), indexing="xy")
    floor = np.stack([x.ravel(), y.ravel()], -1)
    hole = (np.abs(floor[:, 0] - 4.5) < 0.3) & (np.abs(floor[:, 1] - 1.0) < 0.3)
    under_column = np.hypot(floor[:, 0] - 3.0, floor[:, 1] - 2.0) < 0.2  # solid: no floor seen inside
    floor = floor[~hole & ~under_column]  # (floor under the low box is kept: the box itself must mark it)
    parts = [np.column_stack([floor, np.full(len(floor), 0.0)])]

    def block(x0, x1, y0, y1, z0, z1, n):
        return np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), rng.uniform(z0, z1, n)])

    parts.append(block(1.0, 1.3, 1.0, 1.3, 0.0, 0.10, 600))  # low box, 10 cm
    angle = rng.uniform(0, 2 * np.pi, 3000)
    parts.append(np.column_stack([3.0 + 0.2 * np.cos(angle), 2.0 + 0.2 * np.sin(angle), rng.uniform(0, 2.5, 3000)]))
    parts.append(block(0.0, 6.0, 3.0, 3.2, 2.0, 2.2, 3000))  # overhead beam at 2 m
    parts.append(block(4.3, 4.7, 0.8, 1.2, -0.6, -0.5, 300))  # the slab below, seen through the hole
    parts.append(block(2.0, 2.02, 0.2, 2.0, 0.0, 0.04, 400))  # a 4 cm cable: ignored
    points = np.concatenate(parts)
    points[:, 2] += FLOOR_Z + rng.normal(0, 0.005, len(points))
    return points


def cell(grid, xy):
    row, col = grid.world_to_cell(xy)
    return bool(grid.occupied[row, col])


def check_projection(grid, info=True):
    assert grid.resolution == RES
    if info:
        assert abs(grid.info["floor_z"] - FLOOR_Z) < 0.01
        assert grid.info["obstacle_cells"] > 0 and grid.info["missing_floor_cells"] > 0
    assert cell(grid, (1.15, 1.15))  # low 10 cm box kept
    assert cell(grid, (3.0, 2.19)) and cell(grid, (3.0, 2.0))  # column wall and (no floor) inside
    assert not cell(grid, (1.5, 3.1)) and not cell(grid, (5.0, 3.1))  # overhead beam removed
    assert cell(grid, (4.5, 1.0)) and cell(grid, (4.3, 0.8))  # hole (missing floor) is an obstacle
    assert not cell(grid, (2.01, 1.0))  # 4 cm cable below the band
    assert not cell(grid, (0.5, 0.5)) and not cell(grid, (5.5, 2.5))  # open floor is free


@pytest.fixture(scope="module")
def cloud():
    return synthetic_cloud()


def test_projection_of_a_synthetic_cloud(cloud):
    grid = maps.project_point_cloud(cloud, resolution=RES)
    check_projection(grid)
    given = maps.project_point_cloud(cloud, resolution=RES, floor_z=FLOOR_Z)
    assert np.array_equal(given.occupied, grid.occupied) and not given.info["floor_z_estimated"]
    # A taller robot no longer fits under the 2 m beam.
    tall = maps.project_point_cloud(cloud, resolution=RES, max_height=2.5)
    assert tall.occupied[tall.world_to_cell((1.5, 3.1))]
    # The floor estimate ignores the returns from below the slab and the denser-than-floor column.
    assert abs(maps.estimate_floor_z(cloud[:, 2]) - FLOOR_Z) < 0.01


def test_pcd_and_ply_files_project_the_same(tmp_path, cloud):
    PlyData, PlyElement = pytest.importorskip("plyfile").PlyData, pytest.importorskip("plyfile").PlyElement
    PointCloud = pytest.importorskip("pypcd4").PointCloud

    PointCloud.from_xyz_points(cloud.astype(np.float32)).save(tmp_path / "site.pcd")
    vertex = np.array([tuple(p) for p in cloud.astype(np.float32)], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    PlyData([PlyElement.describe(vertex, "vertex")]).write(str(tmp_path / "site.ply"))
    reference = maps.project_point_cloud(cloud.astype(np.float32), resolution=RES)
    for name in ("site.pcd", "site.ply"):
        grid = maps.import_map(tmp_path / name, resolution=RES)
        check_projection(grid)
        assert np.array_equal(grid.occupied, reference.occupied), name
    # Export to ROS and back.
    yaml_path, _ = maps.write_ros_map(reference, tmp_path / "out" / "site.yaml")
    back = maps.read_ros_map(yaml_path)
    assert np.array_equal(back.occupied, reference.occupied)
    np.testing.assert_allclose(back.origin, reference.origin)


def test_malformed_point_clouds_name_the_file(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    PlyData, PlyElement = plyfile.PlyData, plyfile.PlyElement

    def ply(name, rows, dtype=(("x", "f4"), ("y", "f4"), ("z", "f4"))):
        vertex = np.array(rows, dtype=list(dtype))
        PlyData([PlyElement.describe(vertex, "vertex")]).write(str(tmp_path / name))
        return tmp_path / name

    cases = [
        (ply("nan.ply", [(0, 0, 0), (np.nan, 1, 1)]), "1 of 2 points have NaN"),
        (ply("empty.ply", []), "empty point cloud"),
        (ply("noz.ply", [(0, 0)], (("x", "f4"), ("y", "f4"))), "lack properties ['z']"),
        (tmp_path / "missing.pcd", "point-cloud file missing"),
        (tmp_path / "cloud.las", "unknown map format"),
    ]
    (tmp_path / "garbage.pcd").write_text("this is not a point cloud\n")
    cases.append((tmp_path / "garbage.pcd", "malformed PCD"))
    (tmp_path / "garbage.ply").write_bytes(b"ply\nformat nonsense\n")
    cases.append((tmp_path / "garbage.ply", "malformed PLY"))
    for path, problem in cases:
        with pytest.raises(ValueError) as error:
            maps.import_map(path)
        assert str(path) in str(error.value) and problem in str(error.value), str(error.value)
    with pytest.raises(ValueError, match="min_height"):
        maps.project_point_cloud(np.zeros((3, 3)), min_height=1.0, max_height=0.5)


# ---------------------------------------------------------------------------------------------
# Reachability, the example map, the CLI.


def test_flood_fill_matches_scipy_components():
    from scipy import ndimage

    rng = np.random.default_rng(1)
    for density in (0.45, 0.6, 0.75):
        free = rng.random((33, 47)) < density
        seeds = np.zeros_like(free)
        start = tuple(np.argwhere(free)[len(np.argwhere(free)) // 2])
        seeds[start] = True
        labels, _ = ndimage.label(free)
        np.testing.assert_array_equal(np.asarray(flood_fill(free, seeds)), labels == labels[start])


def test_reachability_through_a_doorway():
    occupied = np.zeros((40, 60), bool)
    occupied[:, 30] = True
    occupied[18:22, 30] = False  # a 0.4 m door at 0.1 m cells
    grid = maps.GridMap(occupied, np.zeros_like(occupied), 0.1, (0.0, 0.0))
    ok, reach = maps.grid_map_reachable(grid, (1.0, 2.0), [(5.0, 2.0), (2.0, 3.0)], robot_radius=0.1)
    assert ok and reach.tolist() == [True, True]
    ok, reach = maps.grid_map_reachable(grid, (1.0, 2.0), [(5.0, 2.0), (2.0, 3.0)], robot_radius=0.3)
    assert ok and reach.tolist() == [False, True]


def test_example_map_ships_and_is_navigable():
    path = maps.example_map_path()
    assert path.is_file() and path.with_suffix(".pgm").stat().st_size < 100_000
    grid = maps.read_ros_map(path)
    assert grid.shape == (150, 200) and grid.resolution == 0.25
    lines = [line[2:] for line in path.read_text().splitlines() if line.startswith("# ") and ": " in line]
    comments = dict(line.split(": ", 1) for line in lines)
    bench, zones = (np.array(eval(comments[k])) for k in ("bench_access", "zone_access"))  # noqa: S307
    ok, reach = maps.grid_map_reachable(grid, bench, zones, robot_radius=0.6)
    assert ok and reach.all()


def test_cli_map_import(tmp_path, capsys, cloud):
    np.save(tmp_path / "scan.npy", cloud)
    assert (
        main(
            [
                "map",
                "import",
                str(tmp_path / "scan.npy"),
                "--out",
                str(tmp_path / "out"),
                "--resolution",
                str(RES),
                "--floor-z",
                str(FLOOR_Z),
                "--preview",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "floor z 0.300 m (given)" in out and "wrote" in out
    check_projection(maps.read_ros_map(tmp_path / "out" / "scan.yaml"), info=False)
    assert (tmp_path / "out" / "scan.png").stat().st_size > 0
    # A ROS map re-exported unchanged.
    assert main(["map", "import", str(maps.example_map_path()), "--out", str(tmp_path / "ros")]) == 0
    again = maps.read_ros_map(tmp_path / "ros" / "site_example.yaml")
    original = maps.read_ros_map(maps.example_map_path())
    assert np.array_equal(again.occupied, original.occupied) and np.array_equal(again.unknown, original.unknown)
    # Malformed input: exit status 2 and the file named.
    (tmp_path / "bad.yaml").write_text("image: x.pgm\n")
    assert main(["map", "import", str(tmp_path / "bad.yaml"), "--out", str(tmp_path)]) == 2
    assert "bad.yaml" in capsys.readouterr().err
