"""ibr batch: a local pool and a real Dask LocalCluster, a broken job, the cache across
submissions, a killed worker, malformed batch files."""

import os
import signal
import threading
import time
from pathlib import Path

import pytest
from PIL import Image

from pipeline.core.batch import load_batch, run_dask, run_local
from pipeline.core.errors import InputError

FAST = 'set = { "path.duration" = 1.0, "path.fps" = 8.0 }'


@pytest.fixture(scope="module")
def captures(small_capture, tmp_path_factory):
    from sample_data_gen import generate

    root = tmp_path_factory.mktemp("batch_captures")
    other = generate(root / "other", views=12, novel=0, width=320, height=240, seed=1)
    broken = root / "broken"
    broken.mkdir()
    for i in range(2):
        Image.new("RGB", (32, 24), (i * 50, 0, 0)).save(broken / f"{i}.png")
    return small_capture, other, broken


def _batch_file(path: Path, root: str, captures, eval_=False) -> Path:
    a, b, broken = captures
    path.write_text(
        f"""
[defaults]
methods = ["planar"]
eval = {str(eval_).lower()}
workdir_root = "{root}"
{FAST}

[[jobs]]
name = "a"
photos = "{a}"

[[jobs]]
name = "b"
photos = "{b}"

[[jobs]]
name = "broken"
photos = "{broken}"
"""
    )
    return path


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        yield c


def _keys(result):
    return {m: e["keys"] for m, e in result["methods"].items()}


def test_local_pool_and_dask_agree_and_resubmission_computes_nothing(captures, cluster, tmp_path):
    local = load_batch(_batch_file(tmp_path / "local.toml", str(tmp_path / "local"), captures))
    res_local = run_local(local, workers=2)
    by = {r["name"]: r for r in res_local}
    assert by["a"]["status"] == by["b"]["status"] == "done"
    assert by["broken"]["status"] == "failed" and "at least 3" in by["broken"]["error"]
    for n in ("a", "b"):
        assert Path(by[n]["methods"]["planar"]["video"]).stat().st_size > 0

    dask_jobs = load_batch(_batch_file(tmp_path / "dask.toml", str(tmp_path / "dask"), captures))
    res_dask = run_dask(dask_jobs, cluster.scheduler_address)
    dby = {r["name"]: r for r in res_dask}
    assert dby["a"]["status"] == dby["b"]["status"] == "done"
    assert dby["broken"]["status"] == "failed" and "at least 3" in dby["broken"]["error"]
    for n in ("a", "b"):
        assert _keys(dby[n]) == _keys(by[n]), "local pool and Dask must give identical artifact keys"
        assert Path(dby[n]["methods"]["planar"]["video"]).is_file()

    again = {r["name"]: r for r in run_dask(dask_jobs, cluster.scheduler_address)}
    for n in ("a", "b"):
        assert again[n]["status"] == "done" and again[n]["methods"]["planar"]["computed"] == []


def test_killed_worker_job_is_retried_and_no_partial_artifact_is_trusted(captures, cluster, tmp_path):
    from distributed import Client

    a, _, _ = captures
    (tmp_path / "one.toml").write_text(
        f'[defaults]\nmethods = ["planar"]\neval = false\nworkdir_root = "{tmp_path / "w"}"\n{FAST}\n\n[[jobs]]\nname = "a"\nphotos = "{a}"\n'
    )
    jobs = load_batch(tmp_path / "one.toml")
    out = {}
    t = threading.Thread(target=lambda: out.update(res=run_dask(jobs, cluster.scheduler_address)))
    t.start()
    sfm_dir = tmp_path / "w" / "a" / "cache" / "sfm"
    deadline = time.time() + 120
    while time.time() < deadline and not (sfm_dir.is_dir() and any(sfm_dir.glob(".tmp-*"))):
        time.sleep(0.05)
    assert sfm_dir.is_dir(), "the job should have reached sfm"
    time.sleep(0.5)
    with Client(cluster.scheduler_address) as client:
        pids = client.run(os.getpid)
    for pid in pids.values():
        os.kill(pid, signal.SIGKILL)  # the nannies restart them; the scheduler reschedules the task
    t.join(timeout=300)
    assert not t.is_alive()
    res = out["res"][0]
    assert res["status"] == "done", res
    published = [d for d in sfm_dir.iterdir() if not d.name.startswith(".")]
    assert len(published) == 1 and (published[0] / "artifact.json").is_file()
    assert not list(sfm_dir.glob(".tmp-*"))


@pytest.mark.parametrize(
    "text, message",
    [
        ("[[jobs]]\nname = 'x'\n", "jobs[0] ('x'): 'photos' (a folder path) is missing"),
        ("[[jobs]]\nphotos = 'p'\ncolour = 'red'\n", "jobs[0]: unknown key 'colour'"),
        ("[defaults]\nmethods = 'planar'\n", "no [[jobs]] entries"),
        ("[[jobs]]\nphotos = 'p'\n[[jobs]]\nphotos = 'p'\n", "jobs[1]: job name 'p' is used twice"),
        ("[[jobs]]\nphotos = 'p'\nmethods = [1]\n", "'methods' must be a list"),
        ("[[jobs]\nphotos = 'p'\n", "batch file"),
        ("[defaults]\nbogus = 1\n[[jobs]]\nphotos = 'p'\n", "[defaults] has unknown key 'bogus'"),
        ("[[jobs]]\nphotos = 'p'\nset = { nodot = 1 }\n", "must be stage.param"),
    ],
)
def test_malformed_batch_file_names_the_entry(tmp_path, text, message):
    f = tmp_path / "b.toml"
    f.write_text(text)
    with pytest.raises(InputError) as e:
        load_batch(f)
    assert message in str(e.value)


def test_example_batch_file_is_valid():
    jobs = load_batch(Path(__file__).resolve().parent.parent / "workflows" / "batch.toml")
    assert [j.name for j in jobs] == ["sample-interp", "sample-orbit", "herzjesu"]
    assert jobs[1].sets["path.kind"] == "orbit"


def test_cli_batch_reports_failures_and_writes_batch_json(captures, tmp_path):
    import json

    from click.testing import CliRunner

    from pipeline.cli import cli

    _, _, broken = captures
    f = tmp_path / "b.toml"
    f.write_text(f'[defaults]\nworkdir_root = "{tmp_path / "w"}"\n\n[[jobs]]\nname = "broken"\nphotos = "{broken}"\n')
    res = CliRunner().invoke(cli, ["batch", str(f), "--workers", "1"])
    assert res.exit_code == 1
    assert "broken" in res.output and "failed" in res.output and "at least 3" in res.output
    doc = json.loads((tmp_path / "w" / "batch.json").read_text())
    assert doc["jobs"][0]["status"] == "failed" and doc["jobs"][0]["attempts"] == 1
    res = CliRunner().invoke(cli, ["batch", str(f), "--retry", "1", "--workers", "1"])
    assert json.loads((tmp_path / "w" / "batch.json").read_text())["jobs"][0]["attempts"] == 2
    res = CliRunner().invoke(cli, ["batch", str(tmp_path / "missing.toml")])
    assert res.exit_code == 2 and "does not exist" in res.output
