"""The run directory (DESIGN.md output contract), written from the store's artifacts."""

from __future__ import annotations

import hashlib
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from prefect import task

from zvec_core.cloud import PointCloud
from zvec_core.config import worker_threads
from zvec_core.figures import save_vehicle
from zvec_core.interrupt import is_temporary
from zvec_core.io import atomic_write, write_cloud
from zvec_core.metrics import chamfer, kl_occupancy, no_reference_metrics, uniform_resample
from zvec_core.preprocess import PreprocessRecord
from zvec_core.recompose import RestoredInstance, recompose
from zvec_core.report import ROBUSTNESS, write_report
from zvec_core.rundir import software, write_json
from zvec_core.store import ArtifactStore, artifact_key
from zvec_core.viewer import GENERATED, MEASURED, SCENE_POINTS, cloud_data, decimate, write_data

from .stages import code_version, restore, stage_modules

SCHEMA = "zvec.run/1"


def _preprocess_stage(stage_seconds: dict, record: PreprocessRecord) -> dict:
    doc = json.loads(record.model_dump_json())
    steps = doc.pop("seconds")
    return {**stage_seconds.get("preprocess", {}), **doc, "seconds_by_step": steps}


def _scene_ext(input_format: str) -> str:
    return {"las": "las", "laz": "laz"}.get(input_format, "ply")


@task(name="write-run-directory")
def write_outputs(store_url: str, out: str, scan_key: str, pre_key: str, seg_key: str,
                  vehicles: list[dict], config: dict, input_doc: dict, stage_seconds: dict) -> dict:
    """Recompose the scene and write OUT/ (scene, instances, figures, manifest, report).

    ``vehicles``: one dict per accepted instance with ``id``, ``canon_key``, ``done_key``
    (None if its completion failed), ``error``, ``cache``.
    """
    store = ArtifactStore(store_url)
    out_p = Path(out)
    out_p.mkdir(parents=True, exist_ok=True)
    version = _OUTPUTS_VERSION + code_version(*stage_modules("outputs"))
    outputs_key = artifact_key("outputs", version, config, scan_key, pre_key, seg_key,
                               *[f"{v['id']}:{v.get('done_key')}:{v.get('error')}" for v in vehicles])
    reused = _reuse(out_p, outputs_key, vehicles, stage_seconds)
    if reused is not None:  # same inputs, files intact: only the cache fields change
        write_json(out_p / "manifest.json", reused)
        write_report(out_p, reused)
        return reused
    earlier = _begin_writing(out_p)  # before anything else is made in OUT
    (out_p / "figures").mkdir(exist_ok=True)
    fetched = _from_store(store, out_p, outputs_key, vehicles, input_doc, earlier, stage_seconds)
    if fetched is not None:  # this very run was written before, into another OUT
        (out_p / INCOMPLETE).unlink()
        return fetched
    scan = store.get_cloud(scan_key)
    record = PreprocessRecord.model_validate_json(store.get_bytes(pre_key, "record.json"))
    cleaned_rows = store.get_cloud(pre_key).index
    outliers = store.get_array(pre_key, "outliers.npy")
    seg = store.get_json(seg_key, "instances.json")["instances"]
    for name in ("bev.png", "bev_instances.png"):
        (out_p / "figures" / name).write_bytes(store.get_bytes(seg_key, name))
    by_id = {v["id"]: v for v in vehicles}
    # vehicles are written in threads (file reads and writes, KD-tree metrics and picture
    # drawing release the GIL; the demo's 30 vehicles: 11.1 → 8.6 s)
    with ThreadPoolExecutor(max_workers=worker_threads()) as pool:
        written = list(pool.map(lambda inst: _write_vehicle(store, out_p, scan, inst, by_id.get(inst["id"])), seg))
    docs = [doc for doc, _ in written]
    restored = [r for _, r in written if r is not None]
    used = np.zeros(len(scan), bool)
    for r in restored:
        used[r.measured] = True
    removed = np.zeros(len(scan), bool)
    removed[outliers] = True
    # background: every point not removed as noise and not in a completed vehicle
    background = np.flatnonzero(~removed & ~used)
    scene = recompose(scan, background, restored)
    ext = _scene_ext(input_doc["format"])
    for old in out_p.glob("scene_completed.*"):
        if old.suffix.lstrip(".") != ext:
            old.unlink()
    write_cloud(out_p / f"scene_completed.{ext}", scene)
    viewer = _scene_viewer(out_p, scene, record, config["preprocess"]["band"]["max_height"])
    counts = {s: sum(d["status"] == s for d in docs) for s in ("completed", "failed", "rejected")}
    summary = {**counts, "instances": len(docs), "scene_points": len(scene),
               "generated_points": int(scene.attributes["completed"].sum()),
               "background_points": len(background), "outliers_removed": len(outliers),
               "cache_hits": sum(d["cache"] == "hit" for d in docs),
               "cleaned_points": len(cleaned_rows)}
    extent = scan.xyz[:, :2].max(0) - scan.xyz[:, :2].min(0)  # the scan's box on the floor
    summary.update(extent_m=[float(e) for e in extent], area_m2=float(np.prod(extent)))
    manifest = {"schema": SCHEMA, "input": input_doc, "config": config, "store": store_url,
                "software": software(),
                "stages": {**stage_seconds, "preprocess": _preprocess_stage(stage_seconds, record)},
                "instances": docs, "summary": summary,
                "files": {"scene": f"scene_completed.{ext}", "report": "report.html",
                          "figures": ["figures/bev.png", "figures/bev_instances.png"],
                          "viewer": viewer}}
    write_json(out_p / "manifest.json", manifest)
    write_report(out_p, manifest)
    files = {p.relative_to(out_p).as_posix(): _sha(p) for p in sorted(out_p.rglob("*"))
             if p.is_file() and p.name not in _VOLATILE}
    write_json(out_p / _STAMP, {"key": outputs_key, "files": files})
    # the run directory itself, by its key: a rerun into a new OUT (a nightly or CI job)
    # copies it instead of rebuilding the scene, LAZ, pictures and metrics
    store.put_files(outputs_key, {**{rel: out_p / rel for rel in files},
                                  "manifest.json": out_p / "manifest.json"})
    (out_p / INCOMPLETE).unlink()
    return manifest


def _scene_viewer(out: Path, scene: PointCloud, record: PreprocessRecord, band_top: float) -> str:
    """The scene's 3D view: the vehicles and what stands beside them — points up to the
    height band's top (the ceiling would hide everything from above) — with the vehicles'
    points kept whole up to half of the budget and the rest drawn from the background."""
    n, d = np.asarray(record.ground.normal), record.ground.d
    low = scene.xyz @ n - d <= band_top
    iid = scene.attributes["instance_id"]
    vehicle, background = np.flatnonzero(iid >= 0), np.flatnonzero((iid < 0) & low)
    vehicle = vehicle[decimate(len(vehicle), SCENE_POINTS // 2, seed=1)]
    background = background[decimate(len(background), SCENE_POINTS - len(vehicle), seed=2)]
    rows = np.r_[background, vehicle]
    kind = np.where(iid[rows] < 0, 0, np.where(scene.attributes["completed"][rows] == 1, GENERATED, MEASURED))
    return write_data(out, "scene", cloud_data(scene.world[rows], kind, scene.attributes["confidence"][rows],
                                               limit=SCENE_POINTS, title="scene"))


def _begin_writing(out: Path) -> list[str]:
    """Mark ``out`` as being written until the run directory is whole: the manifest (what
    other programs read) and the stamp go first, and ``INCOMPLETE`` says what happened if
    this run is stopped half-way (the next run replaces it all). Temporary files that a
    killed run left are removed (this run holds OUT's lock: nobody else writes here).
    Returns the files the earlier run's stamp lists."""
    for p in list(out.rglob(".*")):
        if p.is_file() and is_temporary(p.name):
            p.unlink(missing_ok=True)
    try:
        earlier = list(json.loads((out / _STAMP).read_text()).get("files", {}))
    except (OSError, json.JSONDecodeError, AttributeError):
        earlier = []
    with atomic_write(out / INCOMPLETE) as f:
        f.write(b"A zvec run was stopped while writing this run directory: its files are not "
                b"one complete run.\nRerun the same command to replace them (finished stages "
                b"and vehicles come from the store).\n")
    # the manifest, the stamp, and a robustness table of the earlier outputs' vehicles
    for name in ("manifest.json", _STAMP, ROBUSTNESS):
        (out / name).unlink(missing_ok=True)
    return earlier


def _from_store(store: ArtifactStore, out: Path, key: str, vehicles: list[dict],
                input_doc: dict, earlier: list[str], stage_seconds: dict) -> dict | None:
    """The run directory of ``key`` copied from the store into ``out`` (whatever an
    earlier run left there is replaced), with this run's input and cache fields; None if
    the store does not hold it intact."""
    if not store.verify(key):
        return None
    for rel in earlier:  # an earlier, different run's files go first (the preflight let only ours in)
        (out / rel).unlink(missing_ok=True)
    rec = store.record(key)
    store.get_files(key, out)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["input"], manifest["store"] = input_doc, store.url
    manifest = _with_cache_fields(manifest, vehicles, stage_seconds)
    write_json(out / "manifest.json", manifest)
    write_report(out, manifest)
    sums = {rec["names"][n]: d for n, d in rec["files"].items() if rec["names"][n] != "manifest.json"}
    write_json(out / _STAMP, {"key": key, "files": sums})
    return manifest


def _write_vehicle(store: ArtifactStore, out_p: Path, scan: PointCloud, inst: dict,
                   v: dict | None) -> tuple[dict, RestoredInstance | None]:
    """One instance's files, picture and manifest entry; its restored points when completed."""
    doc = {"id": inst["id"], "status": inst["status"], "reason": inst["reason"],
           # its measured points: the band's (stats.n_points, what the filter judged) and its
           # roof above the band (stats.roof) — partial.ply's
           "n_points": inst["stats"]["n_points"] + inst["stats"].get("roof", 0), "score": inst["score"],
           # how well the instance fits a vehicle (zvec_core.instances.vehicle_confidence)
           "confidence": inst.get("confidence"), "stats": inst["stats"],
           "files": {}, "transform": None, "metrics": {}, "cache": None}
    if inst["status"] == "rejected" or v is None:
        return doc, None
    base = Path("instances") / str(inst["id"])
    (out_p / base).mkdir(parents=True, exist_ok=True)
    canon = store.get_cloud(v["canon_key"])
    rows = store.get_array(v["canon_key"], "rows.npy")
    partial = scan.subset(rows)
    partial.attributes["point_index"] = partial.index.copy()
    write_cloud(out_p / base / "partial.ply", partial)
    write_cloud(out_p / base / "canonical_partial.ply", PointCloud(canon.xyz))
    doc["files"] = {"partial": (base / "partial.ply").as_posix(),
                    "canonical_partial": (base / "canonical_partial.ply").as_posix()}
    if v.get("done_key") is None:
        doc.update(status="failed", reason=v.get("error") or "completion failed", cache="miss")
        return doc, None
    rows, generated, transform, done = restore(store, v["canon_key"], v["done_key"])
    gen = done.attributes["generated"].astype(bool)
    confidence = done.attributes.get("confidence", np.where(gen, 0.0, 1.0)).astype(np.float32)
    gen_attrs = {"completed": done.attributes["generated"], "confidence": confidence}
    write_cloud(out_p / base / "canonical_completed.ply", PointCloud(done.xyz, attributes=gen_attrs))
    completed = PointCloud(np.concatenate([scan.xyz[rows], generated]), origin=scan.origin,
                           attributes={"completed": np.r_[np.zeros(len(rows), np.uint8),
                                                          np.ones(len(generated), np.uint8)],
                                       "confidence": np.r_[np.ones(len(rows), np.float32), confidence[gen]]},
                           meta={k: scan.meta[k] for k in ("crs",) if k in scan.meta})
    write_cloud(out_p / base / "completed.ply", completed)
    picture = Path("figures") / f"vehicle_{inst['id']}.png"
    save_vehicle(out_p / picture, done.xyz, gen, confidence)
    kind = np.where(completed.attributes["completed"] == 1, GENERATED, MEASURED)
    view3d = write_data(out_p, f"vehicle_{inst['id']}",
                        cloud_data(completed.world, kind, completed.attributes["confidence"],
                                   title=f"vehicle {inst['id']}"))
    doc["files"].update(completed=(base / "completed.ply").as_posix(),
                        canonical_completed=(base / "canonical_completed.ply").as_posix(),
                        picture=picture.as_posix(), view3d=view3d)
    l1, l2 = chamfer(done.xyz, canon.xyz)
    # a completed vehicle's reason is the completer's note, if it has one (a vehicle seen at
    # one end only is kept as measured, and says so)
    info = store.get_json(v["done_key"], "info.json")
    note = info.get("note")
    # a generative backend's GPU memory and time per stage (genpc); absent for the others
    model_figures = {k: info[k] for k in ("gpu_peak_mb", "stage_seconds") if info.get(k) is not None}
    doc.update(status="completed", reason=note, transform=json.loads(transform.model_dump_json()),
               cache=v.get("cache", "miss"),
               metrics={"n_generated": int(done.attributes["generated"].sum()),
                        "kl_vs_partial": kl_occupancy(canon.xyz, done.xyz),
                        "chamfer_l1_vs_partial": l1, "chamfer_l2_vs_partial": l2,
                        # on 16 384 even samples, GenPC's evaluation size (and 10× cheaper)
                        **no_reference_metrics(uniform_resample(done.xyz)), "seconds": v.get("seconds"),
                        **model_figures})
    return doc, RestoredInstance(inst["id"], rows, generated, confidence[gen])


_STAMP = ".zvec-outputs.json"
INCOMPLETE = "INCOMPLETE"
# not in the stamp or the store: rewritten by every run (plotly.min.js: copied from the package)
_VOLATILE = {"manifest.json", "report.html", _STAMP, INCOMPLETE, "plotly.min.js"}
_OUTPUTS_VERSION = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()[:16]


def _sha(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 22):
            h.update(block)
    return h.hexdigest()


def _reuse(out: Path, key: str, vehicles: list[dict], stage_seconds: dict) -> dict | None:
    """The previous manifest with fresh cache fields, if ``out`` holds this very run's
    outputs and every file still matches its checksum; else None (write everything)."""
    try:
        stamp = json.loads((out / _STAMP).read_text())
        manifest = json.loads((out / "manifest.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if stamp.get("key") != key:
        return None
    for rel, digest in stamp.get("files", {}).items():
        p = out / rel
        if not p.is_file() or _sha(p) != digest:
            return None
    return _with_cache_fields(manifest, vehicles, stage_seconds)


_RUN_FIELDS = ("cache", "wall_seconds")  # of this run's stages (the rest: when computed)


def _with_cache_fields(manifest: dict, vehicles: list[dict], stage_seconds: dict) -> dict:
    """An earlier manifest of the same outputs with this run's cache fields: per vehicle,
    per stage (and the stage's wall seconds in this run)."""
    for name, doc in stage_seconds.items():
        run = {k: doc[k] for k in _RUN_FIELDS if k in doc}
        manifest["stages"].setdefault(name, {}).update(run)
    cache = {v["id"]: v.get("cache") for v in vehicles}
    for doc in manifest["instances"]:
        if doc["status"] in ("completed", "failed") and doc["id"] in cache:
            doc["cache"] = cache[doc["id"]]
    manifest["summary"]["cache_hits"] = sum(d.get("cache") == "hit" for d in manifest["instances"])
    return manifest
