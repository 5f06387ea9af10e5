"""Thin Prefect tasks, one per stage: load inputs from the store, call one zvec_core
function, save the outputs under the artifact key, return the key.

Every task takes its output ``key`` as a parameter (the flow computes it from input keys,
stage name, stage config and the stage's code version, :func:`stage_key`) and Prefect's
cache is keyed on exactly that (``cache_key_fn``; Prefect's default policy includes the
run id and would never hit across runs — NOTES.md). Prefect does not check that what a
cached task wrote still exists, so the flow asks the store first and refreshes the cache
of any task whose artifact is missing or fails its checksum (:func:`fresh`).
"""

from __future__ import annotations

import ast
import hashlib
import importlib
import threading
import time
from pathlib import Path

import numpy as np
from prefect import task

import zvec_core
from zvec_core import complete as complete_mod
from zvec_core import instances as instances_mod
from zvec_core import normalize as normalize_mod
from zvec_core import preprocess as preprocess_mod
from zvec_core.store import ArtifactStore, array_bytes, artifact_key, json_bytes

_VERSIONS: dict[str, str] = {}

# the zvec_core modules each stage's task calls into; what they import (at module level or
# inside a function, within zvec_core) is found by :func:`stage_modules`
_STAGE_ROOTS = {
    "preprocess": ("zvec_core.preprocess",),
    "segment": ("zvec_core.segment", "zvec_core.instances", "zvec_core.bev", "zvec_core.figures"),
    "normalize": ("zvec_core.normalize", "zvec_core.preprocess"),  # its record gives the floor
    "complete": ("zvec_core.complete",),
    # the run directory's files (tasks.outputs adds its own source): scene, clouds, figures,
    # the 3D views' data, metrics; report.html is rewritten by every run
    "outputs": ("zvec_core.recompose", "zvec_core.figures", "zvec_core.viewer", "zvec_core.metrics",
                "zvec_core.io", "zvec_core.rundir"),
}


def code_version(*modules) -> str:
    """Hash of the source files of the modules a stage runs (changes invalidate caches)."""
    names = tuple(m.__name__ for m in modules)
    if names not in _VERSIONS:
        h = hashlib.sha256()
        for m in modules:
            h.update(Path(m.__file__).read_bytes())
        _VERSIONS[names] = h.hexdigest()[:16]
    return _VERSIONS[names]


def _module_file(name: str) -> Path | None:
    """The source file of zvec_core module ``name`` (None if it is not one, e.g. a class)."""
    base = Path(zvec_core.__file__).parent.joinpath(*name.split(".")[1:])
    return next((p for p in (base.with_suffix(".py"), base / "__init__.py") if p.is_file()), None)


def _zvec_imports(name: str) -> set[str]:
    """zvec_core modules that module ``name``'s source imports anywhere (and their packages)."""
    path = _module_file(name)
    package = name if path and path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{parent}.{base}" if base else parent
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)  # ``from pkg import module``
    mods = {m for m in found if m.split(".")[0] == "zvec_core" and _module_file(m)}
    return mods | {m.rsplit(".", i)[0] for m in mods for i in range(1, m.count(".") + 1)}


# per stage, found once per process and under a lock: two runs in threads parsed the same
# sources at once, and CPython 3.11's compiler raised "SystemError: AST constructor recursion
# depth mismatch" in one of them (seen here on 3.11.7, tests/flows/test_concurrency.py)
_STAGE_MODULES: dict[str, tuple] = {}
_STAGE_MODULES_LOCK = threading.Lock()


def stage_modules(stage: str) -> tuple:
    """The zvec_core modules whose code a stage's artifacts depend on: its roots and all
    they import, transitively (a module imported inside a function included), with the
    packages above them (their ``__init__`` runs too)."""
    with _STAGE_MODULES_LOCK:
        if stage not in _STAGE_MODULES:
            todo, seen = list(_STAGE_ROOTS.get(stage, ())), set()
            while todo:
                name = todo.pop()
                if name not in seen:
                    seen.add(name)
                    todo += _zvec_imports(name) - seen
            _STAGE_MODULES[stage] = tuple(importlib.import_module(n) for n in sorted(seen))
        return _STAGE_MODULES[stage]


def stage_key(stage: str, config: dict | None, *inputs: str) -> str:
    mods = stage_modules(stage)
    return artifact_key(stage, code_version(*mods) if mods else "1", config, *inputs)


def _key(context, parameters):
    return parameters["key"]


def retry_unless_bad_input(task, task_run, state) -> bool:
    """Prefect ``retry_condition_fn``: retry failures from outside (I/O, memory, a model
    load), never a :class:`~zvec_core.errors.ZvecError` — bad input fails the same way
    every time, and retrying it only repeats its error (and its log) on the terminal."""
    from zvec_core.errors import ZvecError

    try:
        state.result()
    except ZvecError:
        return False
    except Exception:
        return True
    return True


def fresh(task_fn, store: ArtifactStore, key: str):
    """``task_fn`` with its Prefect cache refreshed unless the store holds a valid artifact."""
    return task_fn.with_options(refresh_cache=not store.verify(key))


@task(name="load-scan", cache_key_fn=_key, retries=2, retry_delay_seconds=2,
      retry_condition_fn=retry_unless_bad_input)
def load_scan(store_url: str, key: str, path: str) -> str:
    """The scan as Parquet in the store (key = hash of the file's bytes)."""
    from zvec_core.io import check_extent, format_of, read_cloud

    store = ArtifactStore(store_url)
    t0 = time.perf_counter()
    cloud = read_cloud(path)
    check_extent(cloud, path)
    store.put_cloud(key, cloud, meta={"path": str(path), "points": len(cloud),
                                      "dropped_non_finite": int(cloud.meta.get("dropped_non_finite", 0)),
                                      "format": format_of(path), "seconds": time.perf_counter() - t0})
    return key


@task(name="preprocess", cache_key_fn=_key)
def preprocess_scan(store_url: str, key: str, scan_key: str, config: dict) -> str:
    from zvec_core.config import PreprocessConfig

    store = ArtifactStore(store_url)
    cfg = PreprocessConfig.model_validate(config)
    scan = store.get_cloud(scan_key)
    cleaned, record = preprocess_mod.preprocess(scan, cfg)
    outliers = preprocess_mod.outlier_rows(scan, cleaned, record, cfg.band)
    above = preprocess_mod.above_band(scan, record, cfg.band)  # (tall vehicles' roofs: segment)
    store.put_cloud(key, cleaned, extra={"record.json": record.model_dump_json().encode(),
                                         "outliers.npy": array_bytes(outliers),
                                         "above_rows.npy": array_bytes(scan.index[above]),
                                         "above_xyz.npy": array_bytes(scan.xyz[above])},
                    meta={"seconds": record.seconds["total"], "points": len(cleaned)})
    return key


@task(name="segment", cache_key_fn=_key, retries=1, retry_condition_fn=retry_unless_bad_input)
def segment_scan(store_url: str, key: str, pre_key: str, config: dict, filter_config: dict) -> str:
    """BEV + segmenter + Eq. 2 filter; instances with their scan rows, pictures."""
    import io

    import cv2

    from zvec_core.bev import rasterize
    from zvec_core.config import FilterConfig, SegmentConfig
    from zvec_core.figures import bev_picture, instances_picture
    from zvec_core.preprocess import PreprocessRecord
    from zvec_core.segment import get_segmenter

    store = ArtifactStore(store_url)
    s_cfg, f_cfg = SegmentConfig.model_validate(config), FilterConfig.model_validate(filter_config)
    cleaned = store.get_cloud(pre_key)
    rec = PreprocessRecord.model_validate_json(store.get_bytes(pre_key, "record.json"))
    above = store.get_array(pre_key, "above_xyz.npy")
    t0 = time.perf_counter()
    bev = rasterize(cleaned.xyz, rec.ground, resolution=s_cfg.resolution, band=rec.band)
    masks = get_segmenter(s_cfg).segment(bev)
    found = instances_mod.lift_and_filter(cleaned.xyz, bev, masks, rec.ground, f_cfg, above=above,
                                          above_top=rec.roof_top)
    seconds = time.perf_counter() - t0
    docs = [{"id": i.id, "status": "accepted" if i.accepted else "rejected", "reason": i.reason,
             "score": i.score, "confidence": i.confidence, "stats": i.stats.model_dump()} for i in found]
    scan_rows = np.concatenate([cleaned.index, store.get_array(pre_key, "above_rows.npy")])
    rows = {f"i{i.id}": scan_rows[i.indices] for i in found}
    buf = io.BytesIO()
    np.savez(buf, **rows)
    pics = {}
    for name, img in (("bev.png", bev_picture(bev)), ("bev_instances.png", instances_picture(bev, found))):
        pics[name] = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()
    store.put(key, {"instances.json": json_bytes({"instances": docs}), "rows.npz": buf.getvalue(), **pics},
              meta={"seconds": seconds, "masks": len(masks), "backend": s_cfg.backend,
                    "image_px": list(bev.shape)})
    return key


@task(name="normalize", cache_key_fn=_key)
def normalize_instances(store_url: str, key: str, scan_key: str, seg_key: str,
                        instance_keys: dict[int, str], config: dict, pre_key: str | None = None,
                        ) -> dict[int, str]:
    """Canonical frame of every accepted vehicle (the scan is read once); each vehicle's
    artifact has its own key, ``key`` is the batch's. With ``pre_key``, the ground plane
    under each vehicle goes along in canonical coordinates (meta ``ground_y``)."""
    import io

    from zvec_core.cloud import PointCloud
    from zvec_core.config import NormalizeConfig
    from zvec_core.preprocess import PreprocessRecord

    store = ArtifactStore(store_url)
    ground = (PreprocessRecord.model_validate_json(store.get_bytes(pre_key, "record.json")).ground
              if pre_key else None)
    scan = store.get_cloud(scan_key)
    cfg = NormalizeConfig.model_validate(config)
    with np.load(io.BytesIO(store.get_bytes(seg_key, "rows.npz"))) as z:
        rows_by_id = {iid: z[f"i{iid}"] for iid in instance_keys}
    stats = {d["id"]: d["stats"] for d in store.get_json(seg_key, "instances.json")["instances"]}
    for iid, ikey in instance_keys.items():
        if store.verify(ikey):
            continue
        rows = rows_by_id[iid]
        view = stats[iid].get("view", "full")
        heading = _end_view_heading(stats[iid], ground) if view == "end" else None
        canonical, transform = normalize_mod.normalize(scan.xyz[rows], cfg, heading=heading)
        digest = hashlib.sha256(canonical.tobytes()).hexdigest()
        meta = {"points_sha256": digest, "instance_id": iid, "view": view}
        if ground is not None:
            meta["ground_y"] = transform.ground_height(scan.xyz[rows], ground.normal, ground.d)
        store.put_cloud(ikey, PointCloud(canonical),
                        extra={"transform.json": transform.model_dump_json().encode(),
                               "rows.npy": array_bytes(rows)},
                        meta=meta)
    store.put(key, {"keys.json": json_bytes({str(k): v for k, v in instance_keys.items()})})
    return instance_keys


def _end_view_heading(stats: dict, ground) -> np.ndarray:
    """The long axis of a vehicle seen at one end only, in scan coordinates: across its
    footprint's long side (which is the end, across the vehicle), in the levelled frame."""
    from zvec_core.bev import leveling_rotation

    a = np.radians(stats["yaw_deg"] + 90.0)
    rot = leveling_rotation(ground.normal) if ground is not None else np.eye(3)
    return rot.T @ np.array([np.cos(a), np.sin(a), 0.0])


# what the manifest says of a vehicle seen at one end only (nothing generated for it)
END_VIEW_NOTE = ("one end seen only: kept as measured, nothing generated — its length, and so "
                 "where its other end is, cannot be told from one end")


def complete_key(config: dict, meta: dict) -> str:
    """The key of one vehicle's completion, from its canonical artifact's ``meta``: what
    :func:`complete_instance` reads besides the points — the ground under the vehicle, and
    its view (one seen at one end only is kept as measured, with :data:`END_VIEW_NOTE`)."""
    view = ("view=end",) if meta.get("view") == "end" else ()
    return stage_key("complete", config, meta["points_sha256"], repr(meta.get("ground_y")), *view)


@task(name="complete", cache_key_fn=_key, retries=2, retry_delay_seconds=5,
      retry_condition_fn=retry_unless_bad_input)
def complete_instance(store_url: str, key: str, canon_key: str, config: dict) -> str:
    """Complete one canonical vehicle (retried: model loads and GPU memory can fail)."""
    from zvec_core.cloud import PointCloud
    from zvec_core.config import CompleteConfig

    store = ArtifactStore(store_url)
    canonical = store.get_cloud(canon_key).xyz
    meta = store.meta(canon_key)
    t0 = time.perf_counter()
    if meta.get("view") == "end":
        done = complete_mod.IdentityCompleter().complete(canonical)
        done.info = {"note": END_VIEW_NOTE}
    else:
        done = complete_mod.get_completer(CompleteConfig.model_validate(config)).complete(
            canonical, ground=meta.get("ground_y"))
    seconds = time.perf_counter() - t0
    cloud = PointCloud(done.points, attributes={"generated": done.generated.astype(np.uint8),
                                                "confidence": done.confidence.astype(np.float32),
                                                "rule": done.rule.astype(np.uint8)})
    store.put_cloud(key, cloud, extra={"info.json": json_bytes(done.info)},
                    meta={"seconds": seconds, "generated": done.n_generated})
    return key


def restore(store: ArtifactStore, canon_key: str, done_key: str):
    """(measured scan rows, generated points in scan-local coordinates, transform)."""
    from zvec_core.normalize import CanonicalTransform

    t = CanonicalTransform.model_validate_json(store.get_bytes(canon_key, "transform.json"))
    rows = store.get_array(canon_key, "rows.npy")
    done = store.get_cloud(done_key)
    gen = done.attributes["generated"].astype(bool)
    return rows, t.inverse(done.xyz[gen]), t, done

