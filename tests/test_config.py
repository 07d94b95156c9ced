import dataclasses

import pytest

from pipeline.config import WORKFLOWS_DIR, build_params, parse_set, read_toml
from pipeline.errors import InputError
from pipeline.stages import STAGES


def test_default_toml_matches_dataclass_defaults():
    cfg = read_toml(WORKFLOWS_DIR / "default.toml")
    for name, stage in STAGES.items():
        defaults = {f.name: f.default for f in dataclasses.fields(stage.params)}
        defaults = {k: list(v) if isinstance(v, tuple) else v for k, v in defaults.items()}
        assert cfg.get(name, {}) == defaults, f"workflows/default.toml [{name}] differs from the stage defaults"


def test_every_preset_is_valid():
    for path in WORKFLOWS_DIR.glob("*.toml"):
        if path.stem == "batch":
            continue
        cfg = read_toml(path)
        for name, values in cfg.items():
            if name == "run":
                continue
            build_params(name, STAGES[name].params, values)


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
    with pytest.raises(InputError, match="sfm.max_features"):
        build_params("sfm", STAGES["sfm"].params, {"max_features": "many"})
    with pytest.raises(InputError, match="matcher"):
        build_params("sfm", STAGES["sfm"].params, {"matcher": "psychic"})
    with pytest.raises(InputError, match="refine_loss"):
        build_params("sfm", STAGES["sfm"].params, {"refine_loss": "l3"})
    with pytest.raises(InputError, match="refine_loss_scale"):
        build_params("sfm", STAGES["sfm"].params, {"refine_loss_scale": 0.0})
