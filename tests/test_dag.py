"""The DAG on its own: planning, the PROXY and RENDERER inputs, keys that change exactly
when a parameter, a version, an input or a fingerprint does, and execution against the
cache, on toy stages that write a file each."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

import pytest

from pipeline.core.cache import Cache
from pipeline.core.dag import execute, inputs_of, plan, resolve_order
from pipeline.core.errors import InputError, StageFailed
from pipeline.core.params import Params, param
from pipeline.core.stage import PROXY, RENDERER, Method, Stage


@dataclass(frozen=True)
class P(Params):
    n: int = param(1, "a number that goes into the output", ge=0)


def _writer(name):
    def run(ctx):
        got = {k: json.loads(a.file("out.json").read_text())["value"] for k, a in sorted(ctx.inputs.items())}
        (ctx.out / "out.json").write_text(json.dumps({"value": f"{name}{ctx.params.n}({','.join(got.values())})"}))
        return {"ran": name}

    return run


def toy(name, needs=(), version="1", fingerprint=None):
    return Stage(name, version, P, tuple(needs), _writer(name), f"toy {name}", fingerprint=fingerprint)


def toy_world(**overrides):
    stages = {
        "a": toy("a"),
        "b": toy("b", ["a"]),
        "p1": toy("p1", ["b"]),
        "p2": toy("p2", ["a"]),
        "extra": toy("extra", ["a"]),
        "show": toy("show", [RENDERER, "b"], fingerprint=lambda src, p, m: {"renderer": m.proxy.name, "version": m.renderer_version}),
        "fit": toy("fit", [PROXY]),
    }
    stages.update(overrides)
    m1 = Method("m1", stages["p1"], lambda arts: None, "1", ("extra",), "toy method 1")
    m2 = Method("m2", stages["p2"], lambda arts: None, "1", (), "toy method 2")
    return stages, m1, m2


def keys(steps):
    return {s.stage.name: s.key for s in steps}


def test_order_expands_proxy_and_renderer_inputs():
    stages, m1, m2 = toy_world()
    assert resolve_order(stages, ["show"], m1) == ["a", "b", "p1", "extra", "show"]
    assert resolve_order(stages, ["show"], m2) == ["a", "p2", "b", "show"]
    assert inputs_of(stages["show"], m1) == ["p1", "extra", "b"]
    assert resolve_order(stages, ["fit"], m2) == ["a", "p2", "fit"]
    assert resolve_order(stages, ["b"], None) == ["a", "b"], "a target that needs no proxy needs no method"
    with pytest.raises(InputError, match="needs a method"):
        resolve_order(stages, ["show"], None)
    with pytest.raises(InputError, match="not part of this version"):
        resolve_order(stages, ["nope"], m1)


def test_a_cycle_is_reported():
    stages = {"x": toy("x", ["y"]), "y": toy("y", ["x"])}
    with pytest.raises(RuntimeError, match="cycle"):
        resolve_order(stages, ["x"], None)


def test_keys_change_exactly_when_their_causes_do():
    stages, m1, m2 = toy_world()
    base = keys(plan(stages, ["show"], {}, None, m1))
    assert base == keys(plan(stages, ["show"], {}, None, m1)), "planning is deterministic"
    # a parameter: that stage and everything downstream
    k = keys(plan(stages, ["show"], {"b": {"n": 2}}, None, m1))
    assert {s for s in k if k[s] != base[s]} == {"b", "p1", "show"}
    # the default value given explicitly is the same configuration
    assert keys(plan(stages, ["show"], {"b": {"n": 1}}, None, m1)) == base
    # a version
    bumped, _, _ = toy_world(extra=toy("extra", ["a"], version="2"))
    k = keys(plan(bumped, ["show"], {}, None, m1))
    assert {s for s in k if k[s] != base[s]} == {"extra", "show"}
    # the renderer's version (a fingerprint): only the stage that renders
    k = keys(plan(stages, ["show"], {}, None, replace(m1, renderer_version="2")))
    assert {s for s in k if k[s] != base[s]} == {"show"}
    # another method: its proxy and what renders it; shared stages keep their keys
    k = keys(plan(stages, ["show"], {}, None, m2))
    assert k["a"] == base["a"] and k["b"] == base["b"] and k["show"] != base["show"]
    # a section of a stage the run does not use is still validated, and changes nothing
    assert keys(plan(stages, ["show"], {"p2": {"n": 5}}, None, m1)) == base


def test_needs_for_leaves_out_the_inputs_a_setting_does_not_read(tmp_path):
    # "b" reads "extra" only while its n is below 2
    reads_extra = lambda p: ("a", "extra") if p.n < 2 else ("a",)  # noqa: E731
    stages, m1, _ = toy_world(b=replace(toy("b", ["a", "extra"]), needs_for=reads_extra))
    base = plan(stages, ["b"], {}, None, m1)
    assert [s.stage.name for s in base] == ["a", "extra", "b"]
    less = plan(stages, ["b"], {"b": {"n": 2}}, None, m1)
    assert [s.stage.name for s in less] == ["a", "b"], "the input it does not read is not planned"
    assert less[-1].input_keys.keys() == {"a"}
    _, arts = execute(less, Cache(tmp_path), None, m1, show_progress=False)
    assert json.loads(arts["b"].file("out.json").read_text())["value"] == "b2(a1())", "nor passed"
    # without parameters (listings) every declared need counts
    assert inputs_of(stages["b"], m1) == ["a", "extra"]
    wrong, _, _ = toy_world(b=replace(toy("b", ["a"]), needs_for=lambda p: ("a", "extra")))
    with pytest.raises(RuntimeError, match="not among its needs"):
        plan(wrong, ["b"], {}, None, m1)


def test_every_section_is_validated_before_any_fingerprint():
    calls = []
    stages, m1, _ = toy_world(a=toy("a", fingerprint=lambda src, p, m: calls.append(1) or "fp"))
    with pytest.raises(InputError, match=r"p2.n = -1: expected >= 0"):
        plan(stages, ["show"], {"p2": {"n": -1}}, None, m1)
    with pytest.raises(InputError, match="unknown stage 'zz'"):
        plan(stages, ["show"], {"zz": {}}, None, m1)
    with pytest.raises(InputError, match="unknown parameter b.m"):
        plan(stages, ["show"], {"b": {"m": 1}}, None, m1)
    assert calls == [], "the source is not fingerprinted for a plan that cannot run"


def test_execute_computes_once_then_takes_from_the_cache(tmp_path):
    stages, m1, _ = toy_world()
    cache = Cache(tmp_path)
    steps = plan(stages, ["show"], {}, None, m1)
    records, arts = execute(steps, cache, None, m1, show_progress=False)
    assert all(r.computed for r in records)
    assert json.loads(arts["show"].file("out.json").read_text())["value"] == "show1(b1(a1()),extra1(a1()),p11(b1(a1())))"
    assert arts["show"].meta["inputs"] == {"p1": arts["p1"].key, "extra": arts["extra"].key, "b": arts["b"].key}
    again, _ = execute(steps, cache, None, m1, show_progress=False)
    assert not any(r.computed for r in again)
    # a damaged artifact is recomputed, the others are not
    arts["b"].file("out.json").write_text("damaged")
    third, _ = execute(steps, cache, None, m1, show_progress=False)
    assert [r.stage for r in third if r.computed] == ["b"]


def test_the_artifact_records_how_long_each_task_of_its_stage_took(tmp_path):
    import time

    def timed(ctx):
        t = ctx.progress.task("waiting", 2)
        time.sleep(0.05)
        t.advance(2)
        t.done()
        for _ in ctx.progress.track(range(3), "counting"):
            pass
        (ctx.out / "out.json").write_text(json.dumps({"value": "t"}))

    stages, m1, _ = toy_world(a=Stage("a", "1", P, (), timed, "timed"))
    _, arts = execute(plan(stages, ["a"], {}, None, m1), Cache(tmp_path), None, m1, show_progress=False)
    tasks = arts["a"].meta["tasks"]
    assert [t["task"] for t in tasks] == ["waiting", "counting"]
    assert tasks[0]["seconds"] >= 0.05 and 0 <= tasks[1]["seconds"] < tasks[0]["seconds"]


def test_a_failing_stage_publishes_nothing(tmp_path):
    def boom(ctx):
        (ctx.out / "half.json").write_text("{}")
        raise ValueError("broken")

    stages, m1, _ = toy_world(b=Stage("b", "1", P, ("a",), boom, "fails"))
    cache = Cache(tmp_path)
    with pytest.raises(StageFailed) as e:
        execute(plan(stages, ["b"], {}, None, m1), cache, None, m1, show_progress=False)
    assert e.value.stage == "b" and e.value.exit_code == 1
    assert [a.stage for a in cache.entries()] == ["a"]
    assert not list((tmp_path / "cache" / "b").glob(".tmp-*"))
