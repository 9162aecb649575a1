"""Bad input to the CLI and to map import: one clear error line and exit status 2, never a traceback; nothing
left behind or overwritten; declared sizes in point-cloud headers checked against the data before reading."""

from __future__ import annotations

import numpy as np
import pytest

from jaxnav import maps
from jaxnav.cli import main

BAD_YAML = "name: x\nrl:\n  episodes: [1, 2\n"  # an unclosed flow sequence


def error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize(
    "command",
    [
        ["train", "{yaml}", "--out", "{tmp}/run"],
        ["curriculum", "{yaml}", "--out", "{tmp}/run"],
        ["sweep", "{yaml}", "--out", "{tmp}/run"],
        ["eval", "--config", "{yaml}"],
        ["eval", "{tmp}/saved"],
        ["export", "{tmp}/saved", "--out", "{tmp}/run"],
    ],
    ids=["train", "curriculum", "sweep", "eval-config", "eval-run", "export"],
)
def test_yaml_syntax_error_names_file_line_and_column(tmp_path, capsys, command):
    (tmp_path / "bad.yaml").write_text(BAD_YAML)
    (tmp_path / "saved").mkdir()
    (tmp_path / "saved" / "config.yaml").write_text(BAD_YAML)
    argv = [a.format(yaml=tmp_path / "bad.yaml", tmp=tmp_path) for a in command]
    assert main(argv) == 2
    err = error_line(capsys)
    name = "saved/config.yaml" if "saved" in " ".join(argv) else "bad.yaml"
    assert name in err and "line 4, column 1" in err and "line 3, column 13" in err, err
    assert not (tmp_path / "run").exists()


def test_override_that_is_not_yaml_is_named(capsys):
    assert main(["eval", "env.params.num_humans=[1,", "--episodes", "2"]) == 2
    assert "override 'env.params.num_humans=[1,'" in error_line(capsys)


def test_eval_of_a_missing_run_directory(tmp_path, capsys):
    assert main(["eval", str(tmp_path / "no_such_run")]) == 2
    err = error_line(capsys)
    assert "no_such_run does not exist" in err and "must look like" not in err
    (tmp_path / "file").write_text("")
    assert main(["eval", str(tmp_path / "file")]) == 2
    assert "is a file, not a run directory" in error_line(capsys)


def test_rejected_config_leaves_no_empty_directory(tmp_path, capsys):
    assert main(["train", "sarl_crowdnav", "rl.learning_rat=0.1", "--out", str(tmp_path / "a" / "run")]) == 2
    assert "learning_rat" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    assert main(["train", "--resume", "--out", str(tmp_path / "missing")]) == 2
    assert "cannot resume" in capsys.readouterr().err and not (tmp_path / "missing").exists()
    (tmp_path / "mine").mkdir()  # a directory the user made is kept
    assert main(["train", "sarl_crowdnav", "rl.learning_rat=0.1", "--out", str(tmp_path / "mine")]) == 2
    assert (tmp_path / "mine").is_dir()
    capsys.readouterr()


def test_a_first_positional_override_is_an_override(tmp_path, capsys):
    """``jaxnav train seed=3``: the default preset with an override, not a preset named 'seed=3'; and under
    ``--resume`` (which trains on with the saved config) an override is refused, not silently dropped."""
    assert main(["train", "rl.learning_rat=0.1", "--out", str(tmp_path / "run")]) == 2
    assert "Key 'learning_rat' not in" in capsys.readouterr().err
    for command in ("train", "curriculum"):
        assert main([command, "--resume", "--out", str(tmp_path / "run"), "seed=3"]) == 2
        assert "with its saved config; got overrides ['seed=3']" in error_line(capsys)


def test_map_import_does_not_overwrite_without_force(tmp_path, capsys):
    src = str(maps.example_map_path())
    assert main(["map", "import", src, "--out", str(tmp_path)]) == 0
    written = tmp_path / "site_example.yaml"
    written.write_text(written.read_text() + "# edited\n")
    assert main(["map", "import", src, "--out", str(tmp_path)]) == 2
    assert "already exist" in error_line(capsys) and "# edited" in written.read_text()
    assert main(["map", "import", src, "--out", str(tmp_path), "--force"]) == 0
    assert "# edited" not in written.read_text()
    # --out naming the YAML itself: the same rule.
    assert main(["map", "import", src, "--out", str(tmp_path / "site.yaml")]) == 0
    assert maps.read_ros_map(tmp_path / "site.yaml").shape == maps.read_ros_map(src).shape
    assert main(["map", "import", src, "--out", str(tmp_path / "site.yaml")]) == 2
    assert "--force" in error_line(capsys)
    assert main(["map", "import", str(written), "--out", str(tmp_path), "--force"]) == 2
    assert "overwrite the source" in error_line(capsys)


def test_map_import_to_an_unwritable_place(tmp_path, capsys):
    src = str(maps.example_map_path())
    (tmp_path / "file.txt").write_text("")
    assert main(["map", "import", src, "--out", str(tmp_path / "file.txt")]) == 2
    assert "is an existing file" in error_line(capsys)
    assert main(["map", "import", src, "--out", str(tmp_path / "file.txt" / "maps")]) == 2
    assert "is a file, not a folder" in error_line(capsys)
    grid = maps.read_ros_map(src)
    with pytest.raises(ValueError, match="cannot write"):
        maps.write_ros_map(grid, tmp_path / "file.txt" / "site.yaml")
    with pytest.raises(ValueError, match="cannot write"):
        maps.write_pgm(tmp_path / "file.txt" / "site.pgm", np.zeros((2, 2), np.uint8))


def test_map_yaml_numbers_written_as_strings(tmp_path, capsys):
    """YAML 1.1 reads 5e-2 as a string; a map YAML means the number. Other strings stay refused."""
    maps.write_pgm(tmp_path / "m.pgm", np.full((4, 6), 254, np.uint8))
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 5e-2\norigin: [-1e1, 2.5E+0, 0]\n")
    grid = maps.read_ros_map(tmp_path / "m.yaml")
    assert grid.resolution == 0.05 and grid.origin == (-10.0, 2.5)
    for bad in ("fifty", "1_0", "nan"):
        (tmp_path / "m.yaml").write_text(f"image: m.pgm\nresolution: '{bad}'\norigin: [0, 0, 0]\n")
        with pytest.raises(ValueError, match="resolution"):
            maps.read_ros_map(tmp_path / "m.yaml")
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 0.05\norigin: [0, 0\n")
    assert main(["map", "import", str(tmp_path / "m.yaml"), "--out", str(tmp_path / "out")]) == 2
    assert "m.yaml: line 4, column 1: not valid YAML" in error_line(capsys)
    assert not (tmp_path / "out").exists()


def test_map_image_size_is_bounded_before_reading(tmp_path, capsys):
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    for size in ("100000 100000", "10000 10000"):  # beyond Pillow's decompression-bomb limit, and below it
        (tmp_path / "m.pgm").write_bytes(f"P5\n{size}\n255\n".encode() + b"abc")
        assert main(["map", "import", str(tmp_path / "m.yaml"), "--out", str(tmp_path / "out")]) == 2
        assert "m.pgm: the image header declares more than 67,108,864 pixels" in error_line(capsys)


def _pcd(tmp_path, name, points, encoding, **header):
    """A PCD written by pypcd4, then its header lines replaced (``POINTS="1000000"``)."""
    pypcd4 = pytest.importorskip("pypcd4")
    path = tmp_path / name
    pypcd4.PointCloud.from_xyz_points(np.asarray(points, np.float32)).save(path, encoding=pypcd4.Encoding(encoding))
    head, sep, data = path.read_bytes().partition(b"\nDATA ")
    lines = [
        f"{line.split()[0]} {header[line.split()[0]]}" if line.split()[0] in header else line
        for line in head.decode().splitlines()
    ]
    path.write_bytes("\n".join(lines).encode() + sep + data)
    return path


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_declaring_more_points_than_it_holds(tmp_path, encoding):
    cloud = np.zeros((64, 3))  # compressible, so pypcd4 really writes binary_compressed
    assert maps.read_point_cloud(_pcd(tmp_path, "ok.pcd", cloud, encoding)).shape == (64, 3)
    path = _pcd(tmp_path, "short.pcd", cloud[:1], encoding, WIDTH="1000000", POINTS="1000000")
    with pytest.raises(ValueError, match="malformed PCD: the header declares POINTS 1000000") as error:
        maps.read_point_cloud(path)
    assert str(path) in str(error.value)


def test_pcd_header_sizes_are_checked_before_reading(tmp_path):
    cloud = np.arange(6.0).reshape(2, 3)
    cases = {
        "POINTS 2 != WIDTH 3": {"WIDTH": "3"},
        "more than the 100,000,000": {"WIDTH": "1000000000000", "POINTS": "1000000000000"},
        "non-negative integers": {"POINTS": "-2"},
        "differ in length": {"SIZE": "4 4"},
    }
    for i, (problem, header) in enumerate(cases.items()):
        with pytest.raises(ValueError, match=problem):
            maps.read_point_cloud(_pcd(tmp_path, f"{i}.pcd", cloud, "binary", **header))
    path = _pcd(tmp_path, "fewer.pcd", cloud, "ascii", WIDTH="1", POINTS="1")  # rows beyond POINTS
    with pytest.raises(ValueError, match="declares POINTS 1 but the data holds 2"):
        maps.read_point_cloud(path)


def test_ply_and_npy_declared_sizes_are_bounded(tmp_path):
    pytest.importorskip("plyfile")
    head = "ply\nformat {}\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    for fmt, body in (("ascii 1.0", b"0 0 0\n"), ("binary_little_endian 1.0", np.zeros(3, "<f4").tobytes())):
        for count, problem in ((10**12, "more than the 100,000,000"), (1000, "1000 vertex")):
            path = tmp_path / "cloud.ply"
            path.write_bytes(head.format(fmt, count).encode() + body)
            with pytest.raises(ValueError, match=problem):
                maps.read_point_cloud(path)
    for shape, problem in (((10**12, 3), "more than the 100,000,000"), ((400, 3), "holds 96 bytes")):
        with (tmp_path / "cloud.npy").open("wb") as file:  # a header declaring `shape`, data for 4 points
            np.lib.format.write_array_header_1_0(file, {"descr": "<f8", "fortran_order": False, "shape": shape})
            file.write(np.zeros((4, 3)).tobytes())
        with pytest.raises(ValueError, match=problem):
            maps.read_point_cloud(tmp_path / "cloud.npy")


def test_help_of_the_touched_commands(capsys):
    for argv, words in (
        (["map", "import", "--help"], ("--force", "FILE.yaml")),
        (["eval", "--help"], ("lab, crowdnav-table, mjx",)),
        (["train", "--help"], ("saved config",)),
    ):
        with pytest.raises(SystemExit):
            main(argv)
        out = " ".join(capsys.readouterr().out.split())  # argparse wraps the lines
        assert all(word in out for word in words), out


def test_export_keeps_the_worker_check_unless_asked():
    from jaxnav.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["export", "RUN", "--out", "ART"]).worker_check is True
    assert parser.parse_args(["export", "RUN", "--out", "ART", "--no-worker-check"]).worker_check is False


def test_configs_load_names_a_yaml_syntax_error(tmp_path):
    """Library callers get the same one-line ``ValueError`` as the CLI, not a raw PyYAML exception."""
    import configs

    (tmp_path / "bad.yaml").write_text(BAD_YAML)
    with pytest.raises(ValueError, match=r"bad.yaml: line 4, column 1: not valid YAML"):
        configs.load(str(tmp_path / "bad.yaml"))
    with pytest.raises(ValueError, match=r"override 'seed=\[1,': the value is not valid YAML"):
        configs.load("sarl_quickstart", ["seed=[1,"])
