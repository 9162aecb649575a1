"""Optional ONNX export (jax2onnx, checked against JAX) and the onnxruntime backend of the runtime.

Tests that convert need jax2onnx and onnxruntime (``pip install 'jaxnav[onnx]'``) and are skipped
without them; the error paths (missing packages, an artifact without ONNX, a tampered or foreign
ONNX file) run everywhere. Networks are tiny so the module stays fast on 2 CPU cores.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import zlib
from pathlib import Path

import jax
import numpy as np
import pytest
from omegaconf import OmegaConf

from export.errors import ArtifactError
from export.manifest import seal
from export.runtime import load_artifact
from jaxnav.cli import main
from tests.export_helpers import MAX_WORKERS, make_artifact, max_ties, random_states, run_with_imports_blocked

RTOL, ATOL = 1e-5, 1e-6
SMALL_SARL = dict(mlp1_dims=(16, 12), mlp2_dims=(12, 8), attention_dims=(12, 1), mlp3_dims=(16, 1))
CASES = {  # name -> (candidate set, network, options, random states checked)
    "sarl": ("holonomic81", "sarl", SMALL_SARL, 300),
    "sarl_lattice": ("husky_lattice", "sarl", SMALL_SARL, 150),
    "cadrl": ("husky_lattice", "cadrl", dict(mlp_dims=(16, 12, 1)), 100),
    "lstm_rl": ("husky_lattice", "lstm_rl", dict(global_state_dim=8, mlp_dims=(16, 1)), 100),
    "lm_sarl": ("holonomic81", "lm_sarl", SMALL_SARL, 100),
}
ROBOT = dict(position=(0.0, 0.0), goal=(4.0, 1.0), velocity=(0.4, 0.0), heading=0.0, speed=0.4, omega=0.0)
WORKERS = dict(positions=[[1.5, 0.2], [2.0, -1.0]], velocities=[[-0.3, 0.0], [0.0, 0.4]], radii=[0.3, 0.3])


def _needs_onnx():
    pytest.importorskip("jax2onnx")
    pytest.importorskip("onnxruntime")


def _onnx_artifact(out_dir, candidate_set, network, options, seed=3):
    """``make_artifact`` rewritten with ``onnx=True`` (same planner, parameters and manifest)."""
    from export.artifact import write_artifact

    planner, pp, ep, params, out = make_artifact(out_dir, candidate_set, network, seed=seed, **options)
    write_artifact(
        out,
        network_name=network,
        planner=planner,
        plan_params=pp,
        env_params=ep,
        net_params=params,
        max_workers=MAX_WORKERS,
        onnx=True,
    )
    return out


@pytest.fixture(scope="module")
def onnx_artifacts(tmp_path_factory):
    _needs_onnx()
    base = tmp_path_factory.mktemp("onnx")
    return {key: _onnx_artifact(base / key, cset, net, opts) for key, (cset, net, opts, _) in CASES.items()}


@pytest.fixture(scope="module")
def plain_artifact(tmp_path_factory):
    return make_artifact(tmp_path_factory.mktemp("plain") / "a", "husky_lattice", "sarl", seed=1, **SMALL_SARL)[-1]


def _copy(src, dst) -> Path:
    shutil.copytree(src, dst)
    return Path(dst)


def _manifest(path) -> dict:
    return json.loads((Path(path) / "manifest.json").read_text())


# ------------------------------------------------------------------ export


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """A run directory (config + one initialised checkpoint) of a small SARL."""
    from training import checkpoint
    from training.trainer import Trainer

    config = {
        "name": "tiny_onnx",
        "imitation": {"episodes": 10, "epochs": 1, "parallel_envs": 10, "batch_size": 10},
        "rl": {"episodes": 10, "parallel_envs": 10, "updates_per_iteration": 1, "capacity": 1000},
        "eval": {"val_episodes": 0, "test_episodes": 0},
        "planner": {"network_options": SMALL_SARL},
    }
    out = tmp_path_factory.mktemp("run")
    trainer = Trainer(config)
    OmegaConf.save(trainer.config, out / "config.yaml")
    state = trainer.init_train_state(trainer.init_net_params(jax.random.key(5)), trainer.empty_memory())
    checkpoint.save(out, 1, state, {"wall_seconds": 0.0})
    return out


@pytest.mark.slow
def test_cli_export_onnx_writes_a_checked_model(small_run, tmp_path, capsys):
    _needs_onnx()
    out = tmp_path / "artifact"
    assert main(["export", str(small_run), "--out", str(out), "--onnx"]) == 0
    assert "sha256" in capsys.readouterr().out
    manifest = _manifest(out)
    section = manifest["onnx"]
    data = (out / "value_net.onnx").read_bytes()
    assert section["file"] == "value_net.onnx" and section["sha256"] == hashlib.sha256(data).hexdigest()
    assert section["opset"] == 18 and section["weights_sha256"] == manifest["weights"]["sha256"]
    assert section["inputs"] == [
        {"name": "state", "shape": ["batch", "workers", 13], "dtype": "float32"},
        {"name": "mask", "shape": ["batch", "workers"], "dtype": "bool"},
    ]
    assert section["outputs"] == [{"name": "value", "shape": ["batch"], "dtype": "float32"}]
    check = section["check"]
    assert check["against"] == "jax" and 0 <= check["max_rel_error"] <= 1e-5 and check["tolerance"] == 1e-5
    assert [81, MAX_WORKERS] in check["cases"]
    numpy_rt, onnx_rt = load_artifact(out), load_artifact(out, backend="onnxruntime")
    assert (numpy_rt.backend, onnx_rt.backend) == ("numpy", "onnxruntime")
    a, b = numpy_rt.plan(ROBOT, WORKERS), onnx_rt.plan(ROBOT, WORKERS)
    assert a.index == b.index and np.allclose(a.values, b.values, rtol=RTOL, atol=ATOL, equal_nan=True)


def test_cli_export_onnx_without_the_packages_names_them(small_run, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "jax2onnx", None)  # find_spec -> None, import -> ImportError
    out = tmp_path / "artifact"
    assert main(["export", str(small_run), "--out", str(out), "--onnx"]) == 2
    err = capsys.readouterr().err
    assert "jax2onnx" in err and "jaxnav[onnx]" in err
    assert not (out / "manifest.json").exists()  # checked before anything is written


@pytest.mark.slow
def test_every_network_converts_with_the_documented_worker_axis(onnx_artifacts):
    for key, out in onnx_artifacts.items():
        section = _manifest(out)["onnx"]
        workers = section["inputs"][0]["shape"][1]
        if CASES[key][1] == "lstm_rl":  # static: jax2onnx lowers its sort (TopK) only for a fixed length
            assert workers == MAX_WORKERS and section["workers_axis"] == "static"
            assert "TopK" in section["workers_axis_note"]
        else:
            assert workers == "workers" and section["workers_axis"] == "dynamic"
        assert section["inputs"][0]["shape"][0] == "batch" and section["check"]["max_rel_error"] <= 1e-5


def test_lstm_rl_with_a_dynamic_worker_axis_fails_clearly(monkeypatch):
    _needs_onnx()
    from export import onnx_export
    from jaxnav import value_networks

    net = value_networks.make_value_network("lstm_rl", global_state_dim=4, mlp_dims=(8, 1))
    params = value_networks.init_params(net, jax.random.key(0), MAX_WORKERS)
    monkeypatch.setitem(onnx_export.WORKER_AXIS, "lstm_rl", ("dynamic", ""))
    with pytest.raises(ArtifactError, match="jax2onnx could not convert the lstm_rl value network"):
        onnx_export.convert("lstm_rl", net, params, MAX_WORKERS)
    with pytest.raises(ArtifactError, match="does not support network 'gru'"):
        onnx_export.convert("gru", net, params, MAX_WORKERS)


def test_a_failed_check_writes_no_onnx(tmp_path, monkeypatch):
    _needs_onnx()
    from export import onnx_export

    monkeypatch.setattr(onnx_export, "TOLERANCE", -1.0)
    with pytest.raises(ArtifactError, match="ONNX check failed: onnxruntime differs from JAX"):
        _onnx_artifact(tmp_path / "a", "husky_lattice", "cadrl", dict(mlp_dims=(8, 1)))
    assert not (tmp_path / "a" / "value_net.onnx").exists()


# ------------------------------------------------------------------ backend parity


@pytest.mark.parametrize("key", list(CASES))
def test_onnxruntime_backend_matches_the_numpy_runtime(onnx_artifacts, key):
    cset, network, _, count = CASES[key]
    numpy_rt = load_artifact(onnx_artifacts[key])
    onnx_rt = load_artifact(onnx_artifacts[key], backend="onnxruntime")
    rng = np.random.default_rng(zlib.crc32(key.encode()))
    ties = 0
    for i, state in enumerate(random_states(rng, count, numpy_rt.config.kinematics)):
        a, b = numpy_rt.plan(*state), onnx_rt.plan(*state)
        np.testing.assert_allclose(b.values, a.values, rtol=RTOL, atol=ATOL, err_msg=f"state {i}")
        assert np.array_equal(a.admissible, b.admissible)
        if a.index != b.index:  # only an exact-to-tolerance tie may flip the argmax
            x, y = a.scores[a.index], a.scores[b.index]
            assert abs(x - y) <= RTOL * max(abs(x), abs(y)) + ATOL, (i, a.index, b.index)
            ties += 1
    assert ties <= max_ties(count)


# ------------------------------------------------------------------ refused artifacts


def test_an_artifact_without_onnx_is_refused_clearly(plain_artifact, tmp_path):
    assert _manifest(plain_artifact)["onnx"] is None
    with pytest.raises(ArtifactError, match=r"has no ONNX model \(exported without --onnx\).*--onnx"):
        load_artifact(plain_artifact, backend="onnxruntime")
    with pytest.raises(ValueError, match="backend must be one of"):
        load_artifact(plain_artifact, backend="tensorrt")


def _fake_onnx(plain_artifact, dst, data=b"not really onnx") -> Path:
    """A plain artifact with an ONNX section whose file and checksum are consistent (but not a model)."""
    out = _copy(plain_artifact, dst)
    manifest = _manifest(out)
    (out / "value_net.onnx").write_bytes(data)
    manifest["onnx"] = {
        "file": "value_net.onnx",
        "sha256": hashlib.sha256(data).hexdigest(),
        "opset": 18,
        "weights_sha256": manifest["weights"]["sha256"],
        "inputs": [
            {"name": "state", "shape": ["batch", "workers", 13], "dtype": "float32"},
            {"name": "mask", "shape": ["batch", "workers"], "dtype": "bool"},
        ],
        "outputs": [{"name": "value", "shape": ["batch"], "dtype": "float32"}],
    }
    (out / "manifest.json").write_text(json.dumps(seal(manifest)))
    return out


def test_missing_or_foreign_onnx_files_are_refused(plain_artifact, tmp_path, monkeypatch):
    out = _fake_onnx(plain_artifact, tmp_path / "fake")
    (out / "value_net.onnx").unlink()
    with pytest.raises(ArtifactError, match="ONNX file 'value_net.onnx' is missing"):
        load_artifact(out, backend="onnxruntime")

    out = _fake_onnx(plain_artifact, tmp_path / "foreign")
    manifest = _manifest(out)
    manifest["onnx"]["weights_sha256"] = "0" * 64
    (out / "manifest.json").write_text(json.dumps(seal(manifest)))
    with pytest.raises(ArtifactError, match="exported from other weights"):
        load_artifact(out, backend="onnxruntime")

    out = _fake_onnx(plain_artifact, tmp_path / "no_ort")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(ArtifactError, match=r"needs the onnxruntime package.*pip install onnxruntime"):
        load_artifact(out, backend="onnxruntime")
    assert load_artifact(out).backend == "numpy"  # the numpy backend never looks at the ONNX file


def test_a_tampered_onnx_file_is_refused(onnx_artifacts, tmp_path):
    out = _copy(onnx_artifacts["sarl"], tmp_path / "tampered")
    data = bytearray((out / "value_net.onnx").read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit in a weight
    (out / "value_net.onnx").write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match=r"SHA-256 .* does not match .*tampered or corrupted ONNX model"):
        load_artifact(out, backend="onnxruntime")
    assert load_artifact(out).backend == "numpy"


# ------------------------------------------------------------------ no JAX, bench


def test_onnxruntime_backend_runs_without_jax(onnx_artifacts):
    proc = run_with_imports_blocked(
        ("jax", "jaxlib", "flax", "optax", "orbax", "chex", "jax2onnx", "onnx", "onnx_ir"),
        f"""
        from export.runtime import load_artifact
        rt = load_artifact({str(onnx_artifacts["lstm_rl"])!r}, backend="onnxruntime")
        r = rt.plan(dict(position=(0, 0), goal=(3, 1), speed=0.5, omega=0.1, velocity=(0.5, 0)),
                    dict(positions=[[1.5, 0.3]], velocities=[[-0.2, 0]], radii=[0.3]))
        empty = rt.plan(dict(position=(0, 0), goal=(3, 1), speed=0.5, omega=0.1, velocity=(0.5, 0)))
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
        print(json.dumps(dict(backend=rt.backend, index=r.index, empty=empty.index, loaded=loaded)))
    """,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["loaded"] == [] and out["backend"] == "onnxruntime" and out["index"] >= 0 and out["empty"] >= 0


def test_bench_runtime_has_onnxruntime_rows(onnx_artifacts, tmp_path):
    out = tmp_path / "bench.json"
    artifact = str(onnx_artifacts["sarl_lattice"])
    assert main(["bench", "runtime", "--artifact", artifact, "--decisions", "20", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["backend"] for r in rows] == ["numpy", "onnxruntime"]
    assert rows[1]["candidates"] == 81 and 0 < rows[1]["p50_ms"] <= rows[1]["p99_ms"] and rows[1]["onnxruntime"]


def test_bench_runtime_notes_a_missing_onnxruntime(plain_artifact, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    out = tmp_path / "bench.json"
    assert main(["bench", "runtime", "--artifact", str(plain_artifact), "--decisions", "10", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert [r["backend"] for r in result["rows"]] == ["numpy"]
    assert "onnxruntime is not installed" in result["onnx_note"]
    assert "onnxruntime rows skipped" in capsys.readouterr().out
