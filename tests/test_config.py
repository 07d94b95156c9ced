"""Parameters: declared once (descriptions, types, bounds), validated before anything runs,
workflows/default.toml generated from the declarations."""

import dataclasses
import os
import time

import pytest
from click.testing import CliRunner

from pipeline.cli import cli
from pipeline.core.config import WORKFLOWS_DIR, parse_set, read_toml
from pipeline.core.errors import InputError
from pipeline.core.params import build_params, describe
from pipeline.core.registry import default_toml, stages
from pipeline.core.run import RunParams

STAGES = stages()


def test_default_toml_is_generated_from_the_declarations():
    assert (WORKFLOWS_DIR / "default.toml").read_text() == default_toml(), (
        "workflows/default.toml is out of step: regenerate it with `ibr params --toml > workflows/default.toml`"
    )
    cfg = read_toml(WORKFLOWS_DIR / "default.toml")
    for name, stage in STAGES.items():
        defaults = {f.name: f.default for f in dataclasses.fields(stage.params)}
        defaults = {k: list(v) if isinstance(v, tuple) else v for k, v in defaults.items()}
        assert cfg[name] == defaults, f"workflows/default.toml [{name}] differs from the stage defaults"


def test_every_parameter_has_a_description():
    for name, stage in {**STAGES, "run": None}.items():
        params = stage.params if stage else RunParams
        for info in describe(params):
            assert len(info.help) > 10, f"{name}.{info.name} has no description"


def test_every_preset_is_valid():
    for path in WORKFLOWS_DIR.glob("*.toml"):
        if path.stem == "batch":
            continue
        cfg = read_toml(path)
        for name, values in cfg.items():
            build_params(name, RunParams if name == "run" else STAGES[name].params, values)


def test_parse_set():
    assert parse_set("sfm.max_features=4096") == ("sfm", "max_features", 4096)
    assert parse_set("sfm.matcher=sequential") == ("sfm", "matcher", "sequential")
    assert parse_set('sfm.intrinsics="1,2,3,4"') == ("sfm", "intrinsics", "1,2,3,4")
    assert parse_set("x.flag=true") == ("x", "flag", True)
    with pytest.raises(InputError):
        parse_set("nodot=3")


def test_build_params_validates():
    p = build_params("sfm", STAGES["sfm"].params, {"max_features": 4096.0})
    assert p.max_features == 4096
    with pytest.raises(InputError, match="unknown parameter sfm.bogus"):
        build_params("sfm", STAGES["sfm"].params, {"bogus": 1})
    with pytest.raises(InputError, match="sfm.max_features = 'many': expected int"):
        build_params("sfm", STAGES["sfm"].params, {"max_features": "many"})
    with pytest.raises(InputError, match=r"sfm.matcher = 'psychic': expected one of 'auto' \| 'exhaustive' \| 'sequential'"):
        build_params("sfm", STAGES["sfm"].params, {"matcher": "psychic"})
    with pytest.raises(InputError, match="refine_loss"):
        build_params("sfm", STAGES["sfm"].params, {"refine_loss": "l3"})
    with pytest.raises(InputError, match=r"sfm.refine_loss_scale = 0.0: expected > 0"):
        build_params("sfm", STAGES["sfm"].params, {"refine_loss_scale": 0.0})
    with pytest.raises(InputError, match=r"gaussians.iterations = -5: expected >= 1"):
        build_params("gaussians", STAGES["gaussians"].params, {"iterations": -5})
    with pytest.raises(InputError, match=r"depth.window = 8: expected an odd number"):
        build_params("depth", STAGES["depth"].params, {"window": 8})
    with pytest.raises(InputError, match=r"sfm.intrinsics = '1,2': .*expected fx,fy,cx,cy"):
        build_params("sfm", STAGES["sfm"].params, {"intrinsics": "1,2"})
    with pytest.raises(InputError, match=r"depth.scale = nan"):
        build_params("depth", STAGES["depth"].params, {"scale": float("nan")})


@pytest.mark.parametrize(
    "args, message",
    [
        (["--set", "gaussians.iterations=-5", "--method", "gs"], "gaussians.iterations = -5: expected >= 1"),
        (["--set", "mesh.blend=fancy", "--method", "gs"], "mesh.blend = 'fancy': expected one of 'ulr' | 'baked'"),
        (["--set", "path.fps=0"], "path.fps = 0.0: expected > 0"),
        (["--method", "nerf"], "unknown method 'nerf'"),
        (["--set", "nostage.x=1"], "unknown stage 'nostage'"),
    ],
)
def test_bad_parameters_exit_2_before_anything_runs(tmp_path, args, message):
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(3):
        (photos / f"{i}.png").write_bytes(b"not decoded: nothing may run")
    t0 = time.perf_counter()
    res = CliRunner().invoke(cli, ["run", str(photos), "--workdir", str(tmp_path / "w"), *args])
    assert res.exit_code == 2, res.output
    assert message in " ".join(res.output.split())
    assert time.perf_counter() - t0 < 5  # validation only; a generous bound for a loaded machine
    assert not (tmp_path / "w").exists()


def test_workdir_that_is_a_file_is_an_input_error(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    afile = tmp_path / "afile"
    afile.write_text("x")
    res = CliRunner().invoke(cli, ["run", str(photos), "--workdir", str(afile)])
    assert res.exit_code == 2 and "is an existing file" in res.output and str(afile) in res.output
    res = CliRunner().invoke(cli, ["run", str(photos), "--workdir", str(afile / "below")])
    assert res.exit_code == 2 and "is a file, not a folder" in res.output


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores directory permissions")
def test_read_only_workdir_is_an_input_error(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        res = CliRunner().invoke(cli, ["run", str(photos), "--workdir", str(ro / "w")])
    finally:
        ro.chmod(0o755)
    assert res.exit_code == 2 and "is not writable" in res.output


def test_ibr_params_and_methods_describe_the_declarations():
    res = CliRunner().invoke(cli, ["params", "depth"])
    assert res.exit_code == 0
    text = " ".join(res.output.split())
    assert "depth.num_depths" in text and "plane-sweep hypotheses" in text and "160" in text
    assert "'auto' | 'cpu' | 'colmap'" in text
    res = CliRunner().invoke(cli, ["params", "nostage"])
    assert res.exit_code == 2 and "unknown stage" in res.output
    res = CliRunner().invoke(cli, ["params", "--toml"])
    assert res.exit_code == 0 and res.output == default_toml()
    res = CliRunner().invoke(cli, ["methods"])
    assert res.exit_code == 0
    for name in ("planar", "mesh", "ldi", "gs"):
        assert name in res.output
    assert "depth" in res.output and "gaussians" in res.output
