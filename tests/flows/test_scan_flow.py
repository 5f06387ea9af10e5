"""The scan flow end to end under the Prefect test server: outputs, caching, failures."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.contract import check_run
from tests.flows.helpers import artifact_file, run_files
from zvec_core.io import read_cloud
from zvec_core.synth import GarageConfig, make_garage, save_scan

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def garage(tmp_path_factory):
    d = tmp_path_factory.mktemp("garage")
    g = make_garage(GarageConfig(seed=7, size=(20.0, 15.0), cars=6, points=500_000,
                                 surface_density=20))
    return g, save_scan(g, d / "g.laz")["scan"]


@pytest.fixture(scope="module")
def reference(garage, tmp_path_factory):
    """One uncached run of the garage (two worker threads), for the tests that read a
    finished run or start from its store — they copy the store before changing anything:
    (manifest, run directory, store)."""
    from prefect.task_runners import ThreadPoolTaskRunner

    from flows.scan import scan_flow

    d = tmp_path_factory.mktemp("reference")
    flow = scan_flow.with_options(task_runner=ThreadPoolTaskRunner(max_workers=2))
    m = flow(str(garage[1]), str(d / "run"), None, str(d / "store"))
    return m, d / "run", d / "store"


def _copied_store(reference, tmp_path: Path) -> Path:
    import shutil

    return Path(shutil.copytree(reference[2], tmp_path / "store"))


def test_end_to_end_then_all_cached_and_identical(garage, reference, tmp_path):
    from flows.scan import scan_flow

    g, scan = garage
    m1, run1, _ = reference
    store = str(_copied_store(reference, tmp_path))
    s = m1["summary"]
    assert s["completed"] >= 5 and s["failed"] == 0
    assert all(d["cache"] == "miss" for d in m1["instances"] if d["status"] == "completed")
    assert sum(d["status"] == "completed" for d in m1["instances"]) >= 5
    check_run(run1)
    scene = read_cloud(run1 / "scene_completed.laz")
    assert {"instance_id", "completed"} <= set(scene.attributes)
    assert scene.meta["las"]["offsets"] == read_cloud(scan).meta["las"]["offsets"]
    assert int(scene.attributes["completed"].sum()) == s["generated_points"] > 0
    doc = json.loads((run1 / "manifest.json").read_text())
    assert doc["schema"] == "zvec.run/1" and doc["input"]["points"] == len(g.cloud)
    assert (run1 / "report.html").read_text().count("<tr>") > s["completed"]

    m2 = scan_flow(str(scan), str(tmp_path / "run2"), None, store)
    assert all(d["cache"] == "hit" for d in m2["instances"] if d["status"] == "completed")
    stages = ("load", "preprocess", "segment", "normalize", "complete")
    # the stage timeline: every stage computed in the first run, taken from the store in the second
    assert [m1["stages"][k]["cache"] for k in stages] == ["miss"] * 5
    assert [m2["stages"][k]["cache"] for k in stages] == ["hit"] * 5
    assert all(m2["stages"][k]["wall_seconds"] >= 0 for k in stages)
    assert sum(d["status"] == "completed" for d in m2["instances"]) >= 5
    assert run_files(run1) == run_files(tmp_path / "run2")  # byte-identical outputs


def test_report_shows_every_vehicle_with_valid_pictures_and_works_offline(reference):
    """report.html of a run: a table row and a section with its figure per vehicle, the
    rejected ones with their reason, every picture a valid PNG, every link and script a
    file of the run directory (no URL anywhere), and the 3D views' data the vehicles' points."""
    from html.parser import HTMLParser

    import cv2
    from scipy.spatial import cKDTree

    from zvec_core.report import summary_markdown
    from zvec_core.viewer import VEHICLE_POINTS, _plotly_source, read_data

    m, run, _ = reference
    page = (run / "report.html").read_text()

    class Links(HTMLParser):
        def __init__(self):
            super().__init__()
            self.refs, self.ids, self.rows, self._row, self._table = [], set(), {}, None, []

        def handle_starttag(self, tag, attrs):
            a = dict(attrs)
            self.ids.add(a.get("id"))
            if tag == "table":
                self._table.append(a.get("id"))
            self.refs += [(tag, a[k]) for k in ("src", "href") if a.get(k)]
            if tag == "tr":
                self._row = []
            if tag == "td" and self._row is not None:
                self._row.append("")

        def handle_data(self, data):
            if self._row:
                self._row[-1] += data.strip()

        def handle_endtag(self, tag):
            if tag == "tr" and self._row:
                self.rows.setdefault(self._table[-1], []).append(self._row)
            if tag == "tr":
                self._row = None
            if tag == "table":
                self._table.pop()

    p = Links()
    p.feed(page)
    vehicles = [d for d in m["instances"] if d["status"] != "rejected"]
    rejected = [d for d in m["instances"] if d["status"] == "rejected"]
    assert len(vehicles) >= 5 and rejected  # the garage has candidates that are not vehicles
    table = {int(r[0]): r for r in p.rows["vehicles"]}
    assert sorted(table) == sorted(d["id"] for d in vehicles)
    for d in vehicles:
        assert table[d["id"]][1] == d["status"] and f"vehicle-{d['id']}" in p.ids
        assert ("img", d["files"]["picture"]) in p.refs
    assert {r[0]: r[1] for r in p.rows["rejected"]} == {f"x{d['id']}": d["reason"] for d in rejected}
    assert not re.search(r"\b(?:https?|ftp|wss?):|\bwww\.", page), "a URL in the page"
    images = [ref for tag, ref in p.refs if tag == "img"]
    assert len(images) == 2 + len(vehicles)  # the two BEV pictures, one figure per vehicle
    for tag, ref in p.refs:
        if ref.startswith("#"):
            assert ref[1:] in p.ids, ref
            continue
        assert not ref.startswith("/") and (run / ref).is_file(), ref
    for ref in images:
        data = (run / ref).read_bytes()
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and img is not None and min(img.shape[:2]) >= 100, ref
    assert (run / "viewer" / "plotly.min.js").read_bytes() == _plotly_source().read_bytes()
    for d in vehicles:  # the 3D view of each vehicle: its completed points, kinds and confidences
        done = read_cloud(run / d["files"]["completed"])
        view = read_data(run / d["files"]["view3d"])
        assert view["n"] == min(len(done), VEHICLE_POINTS)
        # every point shown lies within the 1 mm quantisation of a completed point of its kind
        dist, near = cKDTree(done.world).query(view["xyz"])
        assert dist.max() <= 1e-3
        np.testing.assert_array_equal(view["kind"] == 2, done.attributes["completed"][near] == 1)
        gen = view["kind"] == 2
        np.testing.assert_allclose(view["conf"][gen], done.attributes["confidence"][near][gen], atol=0.5 / 255 + 1e-6)
        if len(done) <= VEHICLE_POINTS:  # all of them
            assert len(np.unique(near)) == len(done)
    scene = read_data(run / m["files"]["viewer"])
    assert set(np.unique(scene["kind"])) == {0, 1, 2}
    md = summary_markdown(run, m)
    assert all(f"\n| {d['id']} | {d['status']} |" in md for d in m["instances"])
    assert md.rstrip().endswith(f"`{run / 'report.html'}`")


def test_robustness_of_a_runs_vehicle_goes_into_its_report(reference, tmp_path, capsys):
    import shutil

    from zvec_core.cli import main

    m, run, _ = reference
    copy = Path(shutil.copytree(run, tmp_path / "run"))
    v = next(d for d in m["instances"] if d["status"] == "completed")
    with pytest.raises(SystemExit) as info:
        main(["robustness", str(copy / v["files"]["partial"]), "--report", str(copy), "--json"])
    assert info.value.code in (0, None)
    res = json.loads(capsys.readouterr().out)
    doc = json.loads((copy / "robustness.json").read_text())
    assert [r[0] for r in doc["rows"]] == ["50 %", "25 %", "10 %", "5 %", "1 %"]
    assert [r[1] for r in doc["rows"]] == [res[k]["vs_raw_down"] for k in ("0.5", "0.25", "0.1", "0.05", "0.01")]
    assert doc["kl_noise_floor"] == res["kl_noise_floor"]
    page = (copy / "report.html").read_text()
    assert 'id="robustness"' in page and f"{res['0.5']['vs_raw_down']:.3g}" in page


def test_genpc_completes_in_the_scan_flow_and_the_manifest_says_its_seconds(reference, garage, tmp_path):
    """Issue 18: the genpc backend through the scan flow's completion tasks, its models
    loaded once from folders (tiny random ones saved as the Hub lays them out); stages
    before completion come from the store."""
    from flows.scan import scan_flow
    from tests.zvec_core import tiny_genpc

    genpc = tiny_genpc.saved(tmp_path / "models")
    store = str(_copied_store(reference, tmp_path))
    m = scan_flow(str(garage[1]), str(tmp_path / "run"), {"complete": {"backend": "genpc", "genpc": genpc}}, store)
    done = [d for d in m["instances"] if d["status"] == "completed"]
    assert m["summary"]["failed"] == 0 and len(done) >= 5
    for d in done:
        assert set(d["metrics"]["stage_seconds"]) == {"depth_prompt", "depth_to_image", "image_to_3d", "fusion"}
        assert d["metrics"]["n_generated"] > 0 and d["metrics"]["seconds"] > 0
    assert m["config"]["complete"]["backend"] == "genpc"
    check_run(tmp_path / "run")


def test_config_change_recomputes_that_stage_and_after(garage, tmp_path):
    from flows.scan import scan_flow

    _, scan = garage
    store = str(tmp_path / "store")
    scan_flow(str(scan), str(tmp_path / "a"), None, store)
    # completer config changes: segmentation stays cached, every completion reruns
    m = scan_flow(str(scan), str(tmp_path / "b"), {"complete": {"prior": {"symmetry": False}}}, store)
    assert all(d["cache"] == "miss" for d in m["instances"] if d["status"] == "completed")
    assert sum(d["status"] == "completed" for d in m["instances"]) >= 5
    seg_keys = [p.name for p in _artifacts_with(Path(store), "instances.json")]
    assert len(seg_keys) == 1  # one segmentation artifact for both runs
    # filter config changes: new segmentation artifact, completions for unchanged vehicles hit
    m = scan_flow(str(scan), str(tmp_path / "c"), {"filter": {"n_min": 301}}, store)
    seg_keys = [p.name for p in _artifacts_with(Path(store), "instances.json")]
    assert len(seg_keys) == 2
    assert all(d["cache"] == "hit" for d in m["instances"] if d["status"] == "completed")
    assert sum(d["status"] == "completed" for d in m["instances"]) >= 5


def test_failed_vehicle_fails_alone_and_rerun_redoes_only_it(garage, tmp_path, monkeypatch):
    from flows.scan import VehiclesFailed, scan_flow
    from zvec_core.complete import _prior

    _, scan = garage
    store = str(tmp_path / "store")
    import flows.scan

    original = _prior.PriorCompleter.complete
    seen, doomed = [], []

    def flaky(self, partial, ground=None):  # one vehicle (the first one asked) always fails
        seen.append(len(partial))
        if not doomed:
            doomed.append(len(partial))
        if len(partial) == doomed[0]:
            raise RuntimeError("injected failure")
        return original(self, partial, ground)

    monkeypatch.setattr(_prior.PriorCompleter, "complete", flaky)
    monkeypatch.setattr(flows.scan, "complete_instance",
                        flows.scan.complete_instance.with_options(retries=0))
    with pytest.raises(VehiclesFailed) as info:
        scan_flow(str(scan), str(tmp_path / "r1"), None, store)
    m = info.value.manifest
    failed = [d for d in m["instances"] if d["status"] == "failed"]
    assert len(failed) == 1 and "injected failure" in failed[0]["reason"]
    assert m["summary"]["completed"] >= 4
    assert (tmp_path / "r1" / "scene_completed.laz").is_file()
    check_run(tmp_path / "r1")
    n_first = len(set(seen))
    monkeypatch.setattr(_prior.PriorCompleter, "complete", original)
    m2 = scan_flow(str(scan), str(tmp_path / "r2"), None, store)
    assert m2["summary"]["failed"] == 0
    redone = [d for d in m2["instances"] if d["cache"] == "miss"]
    assert [d["id"] for d in redone] == [failed[0]["id"]]
    assert n_first >= 5  # every vehicle was attempted in the first run


def test_damaged_cache_is_recomputed(garage, reference, tmp_path):
    from flows.scan import scan_flow

    _, scan = garage
    store = _copied_store(reference, tmp_path)
    m1 = reference[0]
    done = [artifact_file(p, "cloud.parquet") for p in _artifacts_with(store, "info.json")]
    victim = done[0]
    victim.write_bytes(b"garbage")  # a corrupt completion artifact
    m2 = scan_flow(str(scan), str(tmp_path / "r2"), None, str(store))
    misses = [d for d in m2["instances"] if d["cache"] == "miss"]
    assert len(misses) == 1
    assert m2["summary"]["completed"] == m1["summary"]["completed"]


def _serve_complete_vehicles(env: dict, limit: int) -> subprocess.Popen:
    """The complete-vehicles deployment served on CPU by ``flow.serve`` in a subprocess
    against the test server; returns once the server knows the deployment."""
    import time

    from prefect.client.orchestration import get_client

    server = subprocess.Popen(
        [sys.executable, "-c", "from flows.scan import complete_vehicles_flow as f; "
         f"f.serve(name='zvec-complete-vehicles', limit={limit})"],
        env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    with get_client(sync_client=True) as client:
        for _ in range(120):
            try:
                client.read_deployment_by_name("complete-vehicles/zvec-complete-vehicles")
                break
            except Exception:
                time.sleep(0.5)
    return server


def test_gpu_pool_fanout_through_a_served_deployment(garage, reference, tmp_path):
    """``fanout = "gpu-pool"``: ``gpu_batches`` complete-vehicles deployment runs, each a
    batch of vehicles in one process, served here on CPU by ``flow.serve`` in a subprocess
    against the test server."""
    import os

    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL

    from flows.scan import scan_flow

    _, scan = garage
    env = {**os.environ, "PREFECT_API_URL": PREFECT_API_URL.value(),
           "PREFECT_RUNNER_POLL_FREQUENCY": "1", "PYTHONPATH": str(ROOT)}
    server = _serve_complete_vehicles(env, limit=2)
    try:
        store = str(tmp_path / "store")
        m = scan_flow(str(scan), str(tmp_path / "run"), {"fanout": "gpu-pool", "gpu_batches": 2}, store)
        assert m["summary"]["completed"] >= 5 and m["summary"]["failed"] == 0
        assert m["stages"]["complete"]["fanout"] == "gpu-pool"
        with get_client(sync_client=True) as client:
            runs = client.read_flow_runs()
        children = [r for r in runs if r.parameters.get("items")]
        assert len(children) == 2  # two batches, not a run per vehicle
        assert sorted(i["id"] for r in children for i in r.parameters["items"]) == sorted(
            d["id"] for d in m["instances"] if d["status"] == "completed")
        assert all(r.state.is_completed() for r in children)
    finally:
        server.terminate()
        server.wait(timeout=30)
    # the same outputs as completing in-process, each from an empty store (determinism
    # across the fan-out paths), the manifest alike but for timings and the fan-out named
    local, local_run, local_store = reference
    assert local["summary"]["completed"] == m["summary"]["completed"]
    f1, f2 = run_files(tmp_path / "run"), run_files(local_run)
    f1.pop(".zvec-outputs.json"), f2.pop(".zvec-outputs.json")  # its key holds the config
    assert f1 == f2
    a = _manifest_without_timings(tmp_path / "run", tmp_path / "run", tmp_path / "store")
    b = _manifest_without_timings(local_run, local_run, local_store)
    for doc in (a, b):
        doc["stages"]["complete"].pop("fanout")
        doc["config"].pop("fanout", None), doc["config"].pop("gpu_batches", None)
    assert a == b


def test_zvec_run_command(garage, tmp_path, capsys):
    from zvec_core.cli import main

    _, scan = garage
    with pytest.raises(SystemExit) as info:  # --verbose after the command, where users put it
        main(["run", str(scan), "--out", str(tmp_path / "run"), "--store", str(tmp_path / "store"), "--verbose"])
    captured = capsys.readouterr()
    out = captured.out
    assert info.value.code in (0, None)
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    # the summary: the stage table, the table of every vehicle (--verbose), the report last
    assert all(re.search(rf"\b{st}\b.*\b(hit|miss)\b", out) for st in ("load", "preprocess", "segment", "complete"))
    vehicles = [d for d in manifest["instances"] if d["status"] != "rejected"]
    assert all(re.search(rf"│ +{d['id']} │ {d['status']}", out) for d in vehicles)
    assert "vehicles completed" in out
    assert out.rstrip().splitlines()[-1] == f"report: {tmp_path / 'run' / 'report.html'}"
    assert "stage preprocess" in captured.err  # --verbose: the run's log lines on stderr
    assert (tmp_path / "run" / "report.html").is_file()
    with pytest.raises(SystemExit) as info:  # --quiet: the report's path and nothing else
        main(["--quiet", "run", str(scan), "--out", str(tmp_path / "quiet"), "--store", str(tmp_path / "store")])
    assert info.value.code in (0, None)
    assert capsys.readouterr().out == f"report: {tmp_path / 'quiet' / 'report.html'}\n"
    # zvec eval on the run directory scores it against the generator's truth
    with pytest.raises(SystemExit) as info:
        main(["eval", str(tmp_path / "run"), "--truth", str(scan), "--json"])
    assert info.value.code in (0, None)
    scores = json.loads(capsys.readouterr().out)
    assert scores["n_truth"] == 6 and scores["recall"] >= 0.8 and scores["precision"] >= 0.8


def test_rerun_in_place_rewrites_only_the_manifest(garage, tmp_path):
    from flows.scan import scan_flow

    _, scan = garage
    store, run = str(tmp_path / "store"), tmp_path / "run"
    scan_flow(str(scan), str(run), None, store)
    scene = run / "scene_completed.laz"
    before = scene.stat().st_mtime_ns
    m = scan_flow(str(scan), str(run), None, store)
    assert scene.stat().st_mtime_ns == before  # verified by checksum, not rewritten
    assert all(d["cache"] == "hit" for d in m["instances"] if d["status"] == "completed")
    assert sum(d["status"] == "completed" for d in m["instances"]) >= 5
    assert json.loads((run / "manifest.json").read_text())["summary"]["cache_hits"] == m["summary"]["completed"]
    partial = next(run.glob("instances/*/partial.ply"))
    partial.write_bytes(b"damaged")
    scan_flow(str(scan), str(run), None, store)
    assert read_cloud(partial).attributes["point_index"].size > 0  # damaged output rewritten


def test_stage_code_versions_cover_every_module_they_run():
    """A change to any module a stage runs must invalidate its cached artifacts (the body fit
    once lived outside the complete stage's version and edits to it were served stale): every
    module of the stage's package, its ``__init__``, what the stage's task imports (the
    figures in the segment artifact), and what those import, also inside a function."""
    import ast
    import importlib.util
    import inspect
    import pkgutil

    import tasks.stages as stages
    import zvec_core.complete
    import zvec_core.segment

    def files(stage):
        return {Path(m.__file__).resolve() for m in stages.stage_modules(stage)}

    for stage, package in (("complete", zvec_core.complete), ("segment", zvec_core.segment)):
        assert Path(package.__file__).resolve() in files(stage), f"{stage}: {package.__name__}/__init__"
        # every module of the package and of its subpackages (complete/genpc/ is one)
        for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
            path = Path(importlib.util.find_spec(info.name).origin).resolve()
            assert path in files(stage), f"{stage} stage version misses {info.name}"
    tasks = {"preprocess": stages.preprocess_scan, "segment": stages.segment_scan,
             "normalize": stages.normalize_instances, "complete": stages.complete_instance}
    aliases = {"complete_mod": "complete", "instances_mod": "instances", "normalize_mod": "normalize",
               "preprocess_mod": "preprocess"}
    # config and cloud only carry data into the stage (their values are in the key)
    carriers = {"zvec_core.config", "zvec_core.cloud", "zvec_core.store", "zvec_core.errors"}
    for stage, fn in tasks.items():
        tree = ast.parse(inspect.getsource(fn.fn))
        used = {f"zvec_core.{aliases[n.id]}" for n in ast.walk(tree) if isinstance(n, ast.Name) and n.id in aliases}
        used |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        root = Path(zvec_core.__file__).parent
        for name in sorted(m for m in used - carriers if m.startswith("zvec_core.")):
            rel = root.joinpath(*name.split(".")[1:])
            path = (rel.with_suffix(".py") if rel.with_suffix(".py").is_file() else rel / "__init__.py").resolve()
            assert path in files(stage), f"{stage} stage version misses {name}, which its task imports"
    assert Path(zvec_core.__file__).parent.joinpath("figures.py").resolve() in files("segment")
    # a module imported inside a function only (the SAM 3 backend's) is found too
    assert Path(zvec_core.segment.__file__).parent.joinpath("_sam3.py").resolve() in files("segment")
    assert stages.stage_key("segment", {}, "a") != stages.stage_key("normalize", {}, "a")


def test_flow_preflight_refuses_before_any_stage(garage, tmp_path):
    """On a worker the scan flow's first step is the preflight: an OUT that is a file fails
    the run in seconds, before the scan is loaded into the store."""
    from flows.scan import scan_flow
    from zvec_core.errors import FileAccessError

    _, scan = garage
    (tmp_path / "taken").write_text("x")
    store = tmp_path / "store"
    with pytest.raises(FileAccessError, match="is a file, not a folder"):
        scan_flow(str(scan), str(tmp_path / "taken"), None, str(store))
    assert not store.exists() or not any(store.rglob("_artifact.json"))
    with pytest.raises(Exception, match="unknown setting segment.colour"):
        scan_flow(str(scan), str(tmp_path / "run"), {"segment": {"colour": "red"}}, str(store))


def test_rerun_into_a_new_folder_copies_the_run_directory_from_the_store(garage, tmp_path, monkeypatch):
    """What a nightly or CI job does: the same scan into a new OUT. The run directory is
    taken from the store by its key (not recomposed, rewritten and re-scored)."""
    import tasks.outputs
    from flows.scan import scan_flow

    _, scan = garage
    store = str(tmp_path / "store")
    m1 = scan_flow(str(scan), str(tmp_path / "first"), None, store)

    def boom(*a, **k):
        raise AssertionError("the scene was recomposed")

    monkeypatch.setattr(tasks.outputs, "recompose", boom)
    monkeypatch.setattr(tasks.outputs, "save_vehicle", boom)
    m2 = scan_flow(str(scan), str(tmp_path / "nightly"), None, store)
    assert run_files(tmp_path / "first") == run_files(tmp_path / "nightly")
    assert m2["summary"] == {**m1["summary"], "cache_hits": m1["summary"]["completed"]}
    assert m2["store"] == store and m2["input"]["path"] == str(scan)
    check_run(tmp_path / "nightly")
    (tmp_path / "nightly" / "scene_completed.laz").write_bytes(b"damaged")
    monkeypatch.undo()
    scan_flow(str(scan), str(tmp_path / "nightly"), None, store)  # damaged OUT: copied again
    assert run_files(tmp_path / "first") == run_files(tmp_path / "nightly")


def test_zvec_retry_redoes_the_failed_or_named_vehicles_only(garage, tmp_path, monkeypatch, capsys):
    import flows.scan
    from zvec_core.cli import main
    from zvec_core.complete import _prior

    _, scan = garage
    store, run = str(tmp_path / "store"), tmp_path / "run"
    original = _prior.PriorCompleter.complete
    doomed = []

    def flaky(self, partial, ground=None):
        if not doomed:
            doomed.append(len(partial))
        if len(partial) == doomed[0]:
            raise RuntimeError("injected failure")
        return original(self, partial, ground)

    monkeypatch.setattr(_prior.PriorCompleter, "complete", flaky)
    monkeypatch.setattr(flows.scan, "complete_instance",
                        flows.scan.complete_instance.with_options(retries=0))

    def zvec(*argv):
        with pytest.raises(SystemExit) as info:
            main([str(a) for a in argv])
        out = capsys.readouterr()
        return info.value.code or 0, out.out, out.err

    code, _, err = zvec("run", scan, "--out", run, "--store", store)
    assert code == 1 and "1 vehicle(s) failed" in err
    failed = [d["id"] for d in json.loads((run / "manifest.json").read_text())["instances"]
              if d["status"] == "failed"]
    monkeypatch.setattr(_prior.PriorCompleter, "complete", original)
    code, out, err = zvec("retry", run)
    assert code == 0, err
    assert f"retrying vehicle {failed[0]} of" in out
    m = json.loads((run / "manifest.json").read_text())
    assert m["summary"]["failed"] == 0
    assert [d["id"] for d in m["instances"] if d["cache"] == "miss"] == failed
    check_run(run)
    code, out, _ = zvec("retry", run)
    assert code == 0 and "nothing to retry" in out
    other = next(d["id"] for d in m["instances"] if d["status"] == "completed" and d["id"] != failed[0])
    code, out, err = zvec("retry", run, "--vehicle", other)
    assert code == 0, err
    m = json.loads((run / "manifest.json").read_text())
    assert [d["id"] for d in m["instances"] if d["cache"] == "miss"] == [other]
    code, _, err = zvec("retry", run, "--vehicle", 999)
    assert code == 2 and "no vehicle 999 in this run" in err


_FLAKY_SITE = '''
import os
from zvec_core.complete import _prior

_original = _prior.PriorCompleter.complete

def _flaky(self, partial, ground=None):
    # vehicles with an odd number of points fail until the marker file appears
    if len(partial) % 2 and not os.path.exists(os.environ["ZVEC_TEST_HEALED"]):
        raise RuntimeError("injected GPU failure")
    return _original(self, partial, ground)

_prior.PriorCompleter.complete = _flaky
'''


def test_ui_retry_of_a_failed_child_run_then_the_scan_takes_its_results(garage, tmp_path):
    """The UI path: a vehicle fails inside a complete-vehicles batch (alone: the others of
    the batch complete), the scan run reports it; Retry on the child run (here `prefect
    flow-run retry`, what the UI's button does) redoes only that vehicle, and the next scan
    run takes every result from the store."""
    import os
    import time

    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL

    from flows.scan import VehiclesFailed, scan_flow

    _, scan = garage
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_FLAKY_SITE)  # runs in every child process too
    healed = tmp_path / "healed"
    env = {**os.environ, "PREFECT_API_URL": PREFECT_API_URL.value(),
           "PREFECT_RUNNER_POLL_FREQUENCY": "1", "PYTHONPATH": f"{site}{os.pathsep}{ROOT}",
           "ZVEC_TEST_HEALED": str(healed)}
    server = _serve_complete_vehicles(env, limit=1)
    try:
        store = str(tmp_path / "store")
        config = {"fanout": "gpu-pool", "complete": {"prior": {"fit_iterations": 19}}}
        with pytest.raises(VehiclesFailed) as info:
            scan_flow(str(scan), str(tmp_path / "run"), config, store)
        m1 = info.value.manifest
        failed = {d["id"] for d in m1["instances"] if d["status"] == "failed"}
        assert failed and m1["summary"]["completed"] >= 1  # failed alone inside the batch
        assert all("injected GPU failure" in d["reason"] for d in m1["instances"] if d["id"] in failed)
        with get_client(sync_client=True) as client:
            child = next(r for r in client.read_flow_runs() if r.parameters.get("items")
                         and r.parameters["config"]["prior"]["fit_iterations"] == 19)
            assert child.state.is_failed()
        healed.write_text("ok")
        res = subprocess.run([sys.executable, "-m", "prefect", "flow-run", "retry", str(child.id)],
                             env=env, cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stdout + res.stderr
        with get_client(sync_client=True) as client:
            for _ in range(240):
                state = client.read_flow_run(child.id).state
                if state.is_final() and not state.is_failed() or state.is_completed():
                    break
                time.sleep(0.5)
            assert client.read_flow_run(child.id).state.is_completed()
        m2 = scan_flow(str(scan), str(tmp_path / "run"), config, store)
        assert m2["summary"]["failed"] == 0
        assert all(d["cache"] == "hit" for d in m2["instances"] if d["status"] == "completed")
        assert sum(d["status"] == "completed" for d in m2["instances"]) >= 5
        with get_client(sync_client=True) as client:  # the rerun started no new child
            children = [r for r in client.read_flow_runs() if r.parameters.get("items")
                        and r.parameters["config"]["prior"]["fit_iterations"] == 19]
        assert len(children) == 1  # the failed one, retried in place
    finally:
        server.terminate()
        server.wait(timeout=30)


def test_generated_points_lie_on_their_vehicles_and_stand_on_the_floor(garage, reference):
    """What counts and cache flags cannot show: the restored completions are in scene
    coordinates, on the vehicle they complete (its true surface) and not below the floor
    (a restore step that skipped the inverse transform would leave them in a unit box at
    the origin)."""
    from scipy.spatial import cKDTree

    from flows.scan import scan_flow

    g, scan = garage
    m, run, _ = reference
    scene = read_cloud(run / "scene_completed.laz")
    local = scene.world - g.cloud.origin  # the generator's frame
    done = [d for d in m["instances"] if d["status"] == "completed"]
    assert len(done) >= 5
    floor_n = np.asarray(g.planes["ground"]["normal"])
    ratios = []
    for d in done:
        rows = read_cloud(run / d["files"]["partial"]).attributes["point_index"].astype(np.int64)
        truth_id = np.bincount(g.label[rows][g.label[rows] >= 0]).argmax()
        gen = local[(scene.attributes["instance_id"] == d["id"]) & (scene.attributes["completed"] == 1)]
        assert len(gen) > 500
        tree = cKDTree(g.surfaces[truth_id])  # sparse here (20 samples / m²): judge relative
        dist, _ = tree.query(gen)
        measured, _ = tree.query(local[(scene.attributes["instance_id"] == d["id"])
                                       & (scene.attributes["completed"] == 0)])
        # on its vehicle (a restore that skipped the inverse transform is metres off) …
        assert np.median(dist) < 0.5 and np.percentile(dist, 99) < 1.2, (d["id"], np.median(dist))
        ratios.append(np.median(dist) / np.median(measured))
        h = gen @ floor_n - g.planes["ground"]["d"]
        assert h.min() > -0.05 and h.min() < 0.35  # reaches down to the floor, not through it
    # … and, for the typical vehicle, about as close to its true surface as the scan itself
    # (the truth here is sparse, 20 samples per m², so distances are judged relative)
    assert np.median(ratios) < 1.5, ratios


def test_the_complete_tasks_own_retries_retry(garage, tmp_path, monkeypatch):
    """A completion that fails once (a GPU hiccup) succeeds on the task's retry, and the
    vehicle is completed — the only other failure test turns retries off."""
    import flows.scan
    from flows.scan import scan_flow
    from zvec_core.complete import _prior

    _, scan = garage
    original = _prior.PriorCompleter.complete
    calls: dict[int, int] = {}

    def once(self, partial, ground=None):
        calls[len(partial)] = calls.get(len(partial), 0) + 1
        if len(calls) == 1 and calls[len(partial)] == 1:
            raise RuntimeError("transient failure")
        return original(self, partial, ground)

    monkeypatch.setattr(_prior.PriorCompleter, "complete", once)
    monkeypatch.setattr(flows.scan, "complete_instance",
                        flows.scan.complete_instance.with_options(retry_delay_seconds=0))
    m = scan_flow(str(scan), str(tmp_path / "run"), None, str(tmp_path / "store"))
    assert m["summary"]["failed"] == 0 and m["summary"]["completed"] >= 5
    assert sorted(calls.values())[-1] == 2 and list(calls.values()).count(2) == 1


def test_zvec_demo_end_to_end(tmp_path, capsys, monkeypatch):
    """``make demo`` is ``zvec demo``: synthesise the sample, run it, score it against its truth
    (here a smaller sample garage; the command is the same). A second demo reuses the scan and
    takes every vehicle from the store."""
    import functools

    import zvec_core.synth
    from zvec_core.cli import main

    small = functools.partial(GarageConfig, size=(20.0, 15.0), cars=5, points=400_000, surface_density=20)
    monkeypatch.setattr(zvec_core.synth, "GarageConfig", small)
    out = tmp_path / "demo"
    with pytest.raises(SystemExit) as info:
        main(["demo", "--out", str(out), "--seed", "3"])
    text = capsys.readouterr().out
    assert info.value.code in (0, None), text
    assert (out / "garage.laz").is_file() and (out / "garage.truth.json").is_file()
    assert "report.html" in text and (out / "run" / "report.html").is_file()
    check_run(out / "run")
    manifest = json.loads((out / "run" / "manifest.json").read_text())
    done = [d for d in manifest["instances"] if d["status"] == "completed"]
    assert len(done) >= 4 and all(d["cache"] == "miss" for d in done)
    score = {k: float(re.search(rf"{k}\W+([0-9.]+)", text)[1]) for k in ("precision", "recall")}
    assert score["precision"] >= 0.8 and score["recall"] >= 0.8, text  # the score table it ends with
    scan_bytes = (out / "garage.laz").read_bytes()
    with pytest.raises(SystemExit) as info:
        main(["demo", "--out", str(out), "--seed", "3"])
    assert info.value.code in (0, None)
    assert (out / "garage.laz").read_bytes() == scan_bytes
    again = json.loads((out / "run" / "manifest.json").read_text())
    assert all(d["cache"] == "hit" for d in again["instances"] if d["status"] == "completed")


def test_a_vehicle_seen_at_one_end_is_kept_as_measured_with_nothing_generated(tmp_path):
    """A car and, beside it, a van of which only the end and 1.1 m behind it were seen: both
    are vehicles; the van is kept as measured — nothing generated, the manifest says why —
    and its canonical frame has X along the van (its 1.1 m depth), not across its 2 m end."""
    from flows.scan import scan_flow
    from tasks.stages import END_VIEW_NOTE
    from zvec_core.cloud import PointCloud
    from zvec_core.io import write_cloud

    rng = np.random.default_rng(31)

    def slab(n, lo, hi):
        return np.asarray(lo, float) + rng.random((n, 3)) * (np.asarray(hi, float) - lo)

    car = np.concatenate([slab(8000, [2.0, 2.0, 1.40], [6.5, 3.8, 1.45]),  # roof/bonnet
                          slab(3000, [2.0, 2.0, 0.3], [2.05, 3.8, 1.4]),   # its end
                          slab(4000, [2.0, 1.95, 0.3], [6.5, 2.0, 1.4])])  # its side
    van = np.concatenate([slab(6000, [2.0, 5.0, 0.3], [2.08, 7.0, 1.9]),   # the van's end face
                          slab(4000, [2.0, 5.0, 1.85], [3.1, 7.0, 1.9])])  # 1.1 m of its roof
    floor = np.c_[rng.random((40000, 2)) * [12.0, 10.0] - [1.0, 0.5], rng.normal(0, 0.004, 40000)]
    scan = tmp_path / "end.ply"
    write_cloud(scan, PointCloud(np.concatenate([car, van, floor])))
    m = scan_flow(str(scan), str(tmp_path / "run"), None, str(tmp_path / "store"))
    done = [d for d in m["instances"] if d["status"] == "completed"]
    assert len(done) == 2, [(d["status"], d["reason"]) for d in m["instances"]]
    end = [d for d in done if d["stats"]["view"] == "end"]
    assert len(end) == 1
    e, c = end[0], next(d for d in done if d is not end[0])
    assert e["metrics"]["n_generated"] == 0 and e["reason"] == END_VIEW_NOTE
    assert c["metrics"]["n_generated"] > 0 and c["reason"] is None and c["stats"]["view"] == "full"
    assert 0 < e["confidence"] <= 0.5
    canon = read_cloud(tmp_path / "run" / e["files"]["canonical_partial"]).xyz
    ext = np.ptp(canon, axis=0)
    assert ext[0] == pytest.approx(1.1 / 2.0, abs=0.05) and ext[2] == pytest.approx(1.0)
    check_run(tmp_path / "run")


def test_a_van_taller_than_the_band_keeps_its_roof_in_every_output(tmp_path):
    """A 2.4 m van under a 2.8 m ceiling, beside a car: the band (2 m) left the van's roof
    out of segmentation; it comes back into the van's instance — its partial, its manifest
    entry's point count, its points' instance id in the completed scene — and the ceiling
    stays background."""
    from flows.scan import scan_flow
    from zvec_core.cloud import PointCloud
    from zvec_core.io import write_cloud

    from tests.shapes import box_surface

    rng = np.random.default_rng(32)
    van = box_surface(rng, 30000, [1.0, 1.0, 0.3], [6.2, 3.0, 2.4])
    car = box_surface(rng, 20000, [1.0, 4.5, 0.3], [5.4, 6.3, 1.5])
    flat = lambda n, z: np.c_[rng.random((n, 2)) * [10.0, 9.0] - [1.0, 1.0], rng.normal(z, 0.004, n)]  # noqa: E731
    xyz = np.concatenate([van, car, flat(60000, 0.0), flat(60000, 2.8)])
    scan = tmp_path / "tall.ply"
    write_cloud(scan, PointCloud(xyz))
    m = scan_flow(str(scan), str(tmp_path / "run"), None, str(tmp_path / "store"))
    done = [d for d in m["instances"] if d["status"] == "completed"]
    assert len(done) == 2, [(d["status"], d["reason"]) for d in m["instances"]]
    v = max(done, key=lambda d: d["stats"]["roof"])
    partial = read_cloud(tmp_path / "run" / v["files"]["partial"])
    roof = partial.world[:, 2] > 2.0
    assert v["stats"]["roof"] == roof.sum() >= 0.95 * np.count_nonzero(van[:, 2] > 2.0)
    assert v["n_points"] == len(partial)
    assert v["stats"]["height"] <= 2.0 and v["stats"]["roof_height"] == pytest.approx(2.4, abs=0.02)
    from zvec_core.report import summary_markdown

    row = next(r for r in summary_markdown(tmp_path / "run", m).splitlines() if r.startswith(f"| {v['id']} |"))
    assert " × 2.4" in row  # the report's L × W × H: the van's top, not the band's 2 m
    assert np.all(partial.attributes["point_index"][roof] < len(van))  # the van's own: no ceiling
    assert min(d["stats"]["roof"] for d in done) == 0  # the car stays under the band
    (path,) = (tmp_path / "run").glob("scene_completed.*")  # (the input's format family)
    scene = read_cloud(path)
    measured = scene.attributes["completed"] == 0
    top = measured & (scene.world[:, 2] > 2.0) & (scene.world[:, 2] < 2.6)
    assert np.all(scene.attributes["instance_id"][top] == v["id"])
    check_run(tmp_path / "run")


def _artifacts_with(store: Path, name: str) -> list[Path]:
    """The artifact folders of the store holding a file ``name`` (which stage made them)."""
    return sorted(p.parent for p in store.glob("*/*/_artifact.json") if artifact_file(p.parent, name))


def test_damaged_or_deleted_artifacts_of_every_stage_are_detected_and_recomputed(garage, reference, tmp_path):
    """Behind Prefect's cache records: the loaded scan truncated, the preprocessed cloud with
    one byte altered, the segmentation's rows deleted, one vehicle's canonical artifact
    deleted whole and one completion truncated. The rerun finds each by its checksum (or its
    absence), recomputes it, and writes byte-identical outputs; afterwards every artifact in
    the store verifies."""
    from flows.scan import scan_flow
    from zvec_core.store import ArtifactStore

    _, scan = garage
    store = _copied_store(reference, tmp_path)
    loaded = [p for p in _artifacts_with(store, "cloud.parquet") if "format" in
              json.loads((p / "_artifact.json").read_text())["meta"]]
    pre = _artifacts_with(store, "record.json")
    seg = _artifacts_with(store, "instances.json")
    canon = _artifacts_with(store, "transform.json")
    done = _artifacts_with(store, "info.json")
    assert len(loaded) == len(pre) == len(seg) == 1 and len(canon) == len(done) >= 5
    data = artifact_file(loaded[0], "cloud.parquet").read_bytes()
    artifact_file(loaded[0], "cloud.parquet").write_bytes(data[: len(data) // 3])
    data = bytearray(artifact_file(pre[0], "cloud.parquet").read_bytes())
    data[len(data) // 2] ^= 0x40
    artifact_file(pre[0], "cloud.parquet").write_bytes(bytes(data))
    artifact_file(seg[0], "rows.npz").unlink()
    import shutil

    shutil.rmtree(canon[0])
    data = artifact_file(done[1], "cloud.parquet").read_bytes()
    artifact_file(done[1], "cloud.parquet").write_bytes(data[:100])
    m2 = scan_flow(str(scan), str(tmp_path / "r2"), None, str(store))
    assert m2["summary"]["failed"] == 0
    assert run_files(reference[1]) == run_files(tmp_path / "r2")
    st = ArtifactStore(str(store))
    for folder in (p for p in store.glob("*/*") if p.is_dir()):
        assert st.verify(folder.name), folder


def test_an_artifact_of_an_older_stage_code_version_is_not_used(garage, reference, tmp_path, monkeypatch):
    """The segment stage's code changes (its code version, the hash of the modules it runs,
    is part of its key and so of every key made from its output): the rerun keeps the
    preprocessed cloud, makes a new segmentation and new canonical vehicles — never the
    older ones. A completion is keyed by its canonical points and the completer's own code,
    so where the new segmentation gives a vehicle the same points its completion is reused."""
    from flows.scan import scan_flow
    from tasks import stages

    _, scan = garage
    store = _copied_store(reference, tmp_path)
    m1 = reference[0]
    before = {n: _artifacts_with(store, n) for n in ("record.json", "instances.json", "transform.json",
                                                     "info.json")}
    real = stages.code_version

    def newer_segment(*modules):
        v = real(*modules)
        return v + "+1" if "zvec_core.segment" in {m.__name__ for m in modules} else v

    monkeypatch.setattr(stages, "code_version", newer_segment)
    m2 = scan_flow(str(scan), str(tmp_path / "r2"), None, str(store))
    after = {n: _artifacts_with(store, n) for n in before}
    assert after["record.json"] == before["record.json"]  # preprocessing reused
    assert len(after["instances.json"]) == 2  # a second segmentation
    n = m1["summary"]["completed"]
    assert len(after["transform.json"]) == 2 * n  # every vehicle normalised again, new keys
    assert after["info.json"] == before["info.json"]  # the same points: the same completions
    assert m2["summary"]["completed"] == n
    f1, f2 = run_files(reference[1]), run_files(tmp_path / "r2")
    assert f1.pop(".zvec-outputs.json") != f2.pop(".zvec-outputs.json")  # made from other keys …
    assert f1 == f2  # … the same files


def _manifest_without_timings(run: Path, *paths: Path) -> dict:
    """The manifest with every timing removed and the run's own folders named alike."""
    text = (run / "manifest.json").read_text()
    for k, p in enumerate(paths):
        text = text.replace(str(p), f"<path{k}>")

    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if "seconds" not in k and k != "started"}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return x

    return strip(json.loads(text))


def test_same_input_same_output_from_scratch_with_one_or_two_worker_threads(garage, reference, tmp_path):
    """The scan run from an empty store (nothing cached) completing its vehicles with one
    worker thread, against the reference run's two: byte-identical scene, instance files
    and pictures, and the same manifest but for its timings."""
    from prefect.task_runners import ThreadPoolTaskRunner

    from flows.scan import scan_flow

    _, scan = garage
    run, store = tmp_path / "run", tmp_path / "store"
    flow = scan_flow.with_options(task_runner=ThreadPoolTaskRunner(max_workers=1))
    m = flow(str(scan), str(run), None, str(store))
    assert m["summary"]["completed"] >= 5
    assert all(d["cache"] == "miss" for d in m["instances"] if d["status"] == "completed")
    _, r2, s2 = reference
    assert run_files(run) == run_files(r2)
    assert _manifest_without_timings(run, run, store) == _manifest_without_timings(r2, r2, s2)
