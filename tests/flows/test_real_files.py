"""Real-world LAS/LAZ files through `zvec run` (issue 21): every file either runs to a
clean end with a complete run directory or is refused with one line; no traceback ever
reaches the terminal, and an unexpected failure in any stage is one line naming the stage
and the log file that holds its trace."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from tests.contract import check_run
from tests.las_corpus import make_corpus

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return make_corpus(tmp_path_factory.mktemp("corpus"))


def _zvec(args, env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "zvec_core.cli", *args], capture_output=True,
                          text=True, env=env, cwd=ROOT, timeout=300)


def _assert_complete_run(out: Path) -> dict:
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["schema"] == "zvec.run/1"
    for rel in (manifest["files"]["scene"], "report.html", "figures/bev.png",
                "figures/bev_instances.png"):
        assert (out / rel).is_file(), rel
    for inst in manifest["instances"]:
        for rel in inst["files"].values():
            assert (out / rel).is_file(), rel
    check_run(out)
    return manifest


def test_zvec_run_over_the_real_file_corpus(corpus, tmp_path):
    from prefect.settings import PREFECT_API_URL

    env = {**os.environ, "PREFECT_API_URL": PREFECT_API_URL.value(), "PYTHONPATH": str(ROOT),
           "ZVEC_LOG_DIR": str(tmp_path / "logs"), "ZVEC_STORE": str(tmp_path / "store")}

    def one(item):
        path, expect = item
        out = tmp_path / "runs" / path.name.replace(".", "_")  # array_extra.las and .laz: two OUTs
        return path, expect, out, _zvec(["run", str(path), "--out", str(out)], env)

    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(one, corpus))
    outcomes = {}
    for path, expect, out, res in results:
        terminal = res.stdout + res.stderr
        assert "Traceback" not in terminal, (path.name, terminal)
        assert res.returncode in (0, 2), (path.name, terminal)
        assert len(res.stderr.strip().splitlines()) <= 1, (path.name, res.stderr)
        if res.returncode == 0:
            assert expect in ("ok", "either"), (path.name, terminal)
            manifest = _assert_complete_run(out)
            outcomes[path.name] = manifest
        else:
            assert expect in ("refuse", "either"), (path.name, terminal)
            assert res.stderr.startswith(f"zvec: error: {path}: "), res.stderr
            assert not out.exists()  # nothing written
    # the refusals say why, in the words of the issue
    refused = {p.name: r.stderr for p, _, _, r in results if r.returncode == 2}
    assert "too few points to fit a floor: 50" in refused["tiny_50.las"]
    assert "no floor found" in refused["no_floor.las"]
    # the garage's vehicles were completed; its scene keeps the CRS and the array dimension
    from zvec_core.io import read_cloud

    g = outcomes["garage_crs.laz"]
    assert g["summary"]["completed"] >= 3
    scene = read_cloud(tmp_path / "runs" / "garage_crs_laz" / g["files"]["scene"])
    src = read_cloud(next(p for p, _ in corpus if p.name == "garage_crs.laz"))
    assert scene.meta["crs"]["epsg"] == 32633
    assert scene.meta["las"]["vlrs"] == src.meta["las"]["vlrs"]
    colours = scene.attributes["Colors"]
    assert colours.shape == (len(scene), 3) and colours.dtype == np.uint8
    from scipy.spatial import cKDTree

    measured = scene.attributes["completed"] == 0
    tree = cKDTree(src.world)
    dist, row = tree.query(scene.world[measured])
    assert dist.max() < 1e-6  # every measured point is a point of the scan …
    differ = np.flatnonzero(np.any(colours[measured] != src.attributes["Colors"][row], axis=1))
    # … with its colours (where two scan points share a position, either one's)
    twin, _ = tree.query(scene.world[measured][differ], k=2)
    assert len(differ) < 0.01 * len(row) and (twin[:, 1] < 1e-6).all()
    assert (~measured).sum() > 1000
    # per-point confidence (DESIGN.md): 1 for what was measured, in [0, 1) for generated points
    conf = scene.attributes["confidence"]
    assert conf.dtype == np.float32 and (conf[measured] == 1).all()
    assert (conf[~measured] >= 0).all() and (conf[~measured] < 1).all() and np.ptp(conf[~measured]) > 0.3
    # the vehicles' own files carry the CRS as WKT too (scene coordinates)
    inst = next(i for i in g["instances"] if i["status"] == "completed")
    for rel in (inst["files"]["partial"], inst["files"]["completed"]):
        assert read_cloud(tmp_path / "runs" / "garage_crs_laz" / rel).meta["crs"]["wkt"] == src.meta["crs"]["wkt"]
    # every LAS version / point format came through with its CRS
    for name, m in outcomes.items():
        if name.startswith("v1"):
            s = read_cloud(tmp_path / "runs" / name.replace(".", "_") / m["files"]["scene"])
            assert s.meta["crs"]["epsg"] == 32633, name
            assert s.meta["las"]["point_format"] == int(name.split("_pf")[1].split(".")[0])


# ------------------------------------------------------------- failures injected per stage

def _boom(*args, **kwargs):
    raise RuntimeError("injected failure")


@pytest.fixture(scope="module")
def garage_file(corpus):
    return next(p for p, _ in corpus if p.name == "garage_crs.laz")


@pytest.mark.parametrize("stage,target", [
    ("load", "zvec_core.store.ArtifactStore.put_cloud"),
    ("preprocess", "zvec_core.preprocess.denoise"),
    ("segment", "zvec_core.bev.rasterize"),
    ("normalize", "zvec_core.normalize.normalize"),
    ("write", "zvec_core.recompose.recompose"),
])
def test_an_unexpected_failure_in_any_stage_is_one_line(stage, target, garage_file, tmp_path,
                                                        monkeypatch, capfd):
    import importlib

    from zvec_core.cli import main

    module, _, attr = target.rpartition(".")
    try:
        owner = importlib.import_module(module)
    except ModuleNotFoundError:  # a class attribute
        mod, _, cls = module.rpartition(".")
        owner = getattr(importlib.import_module(mod), cls)
    monkeypatch.setattr(owner, attr, _boom)
    if stage == "write":
        import tasks.outputs

        monkeypatch.setattr(tasks.outputs, "recompose", _boom)
    monkeypatch.setenv("ZVEC_LOG_DIR", str(tmp_path / "logs"))
    with pytest.raises(SystemExit) as info:
        main(["run", str(garage_file), "--out", str(tmp_path / "run"), "--store", str(tmp_path / "store")])
    captured = capfd.readouterr()
    terminal = captured.out + captured.err
    assert info.value.code == 1
    assert "Traceback" not in terminal
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(f"zvec: internal error in stage {stage}: RuntimeError: injected failure")
    log = Path(lines[0].rsplit("full trace in ", 1)[1].rstrip(")"))
    text = log.read_text()
    assert "Traceback" in text and "injected failure" in text


def test_a_failing_completer_fails_its_vehicles_only(garage_file, tmp_path, monkeypatch, capfd):
    import flows.scan
    import zvec_core.complete
    from zvec_core.cli import main

    monkeypatch.setattr(zvec_core.complete, "get_completer", _boom)
    # the task's own retries (5 s apart) would only repeat the injected failure
    monkeypatch.setattr(flows.scan, "complete_instance", flows.scan.complete_instance.with_options(retries=0))
    with pytest.raises(SystemExit) as info:
        main(["run", str(garage_file), "--out", str(tmp_path / "run"), "--store", str(tmp_path / "store")])
    captured = capfd.readouterr()
    assert info.value.code == 1
    assert "Traceback" not in captured.out + captured.err
    assert len(captured.err.strip().splitlines()) == 1
    assert "vehicle(s) failed" in captured.err and "injected failure" in captured.err
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert manifest["summary"]["failed"] >= 3 and manifest["summary"]["completed"] == 0
