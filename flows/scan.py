"""Prefect flows: ``scan`` (a whole scan, end to end) and ``complete-instance`` (one vehicle).

``scan``: load → preprocess → segment (+ filter) → normalise each vehicle → complete each
vehicle → recompose + metrics + report into the run directory. Completion fans out
in-process (thread pool, default) or as one ``complete-instance`` deployment run per
vehicle on the GPU work pool (``fanout = "gpu-pool"``), awaited concurrently. A vehicle
whose completion fails fails alone: the scan still recomposes the others, records it as
``failed`` with the error, and then the flow run ends Failed (exit code 1 in the CLI). Every
step is cached by its artifact key, so the next run — or ``prefect flow-run retry`` of the
child — redoes only that vehicle.
"""

from __future__ import annotations

import zvec_core  # noqa: F401  (first: its BLAS thread setting must precede numpy and scipy)

import contextlib
from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)
from prefect.futures import as_completed
from prefect.task_runners import ThreadPoolTaskRunner

from tasks.outputs import write_outputs
from tasks.stages import (
    complete_instance,
    fresh,
    load_scan,
    normalize_instances,
    preprocess_scan,
    segment_scan,
    stage_key,
)
from zvec_core.config import RunConfig, worker_threads
from zvec_core.errors import StageError, ZvecError
from zvec_core.io import file_sha256, format_of
from zvec_core.preflight import preflight
from zvec_core.runlock import run_lock
from zvec_core.store import ArtifactStore, default_store


class VehiclesFailed(RuntimeError):
    """Raised at the end of a scan run whose outputs are written but some vehicles failed."""

    def __init__(self, failed: dict[int, str], manifest: dict):
        self.failed, self.manifest = failed, manifest
        super().__init__(f"{len(failed)} vehicle(s) failed: " +
                         "; ".join(f"{k}: {v}" for k, v in sorted(failed.items())))




@contextlib.contextmanager
def stage(name: str, scan: str | None = None):
    """Name the stage that is running (the CLI's progress line reads the log message) and
    turn an unexpected exception in it into :class:`StageError` naming it; bad input
    (:class:`ZvecError`) passes through, with the scan's path when it names no file."""
    get_run_logger().info("stage %s", name)
    try:
        yield
    except ZvecError as exc:
        if exc.path is None and scan is not None:
            raise type(exc)(exc.problem, scan) from None
        raise
    except Exception as exc:
        raise StageError(name, exc) from exc


def _run(task_fn, store: ArtifactStore, key: str, *args):
    """Run a cached stage task; returns (key, "hit" | "miss")."""
    state = fresh(task_fn, store, key)(store.url, key, *args, return_state=True)
    return state.result(), ("hit" if state.name == "Cached" else "miss")


@flow(name="complete-instance", log_prints=True)
def complete_instance_flow(store: str, key: str, canon_key: str, config: dict) -> str:
    """Complete one canonical vehicle (the GPU pool's deployment)."""
    s = ArtifactStore(store)
    return _run(complete_instance, s, key, canon_key, config)[0]


@task(name="complete-on-gpu-pool")
def complete_via_deployment(deployment: str, store: str, key: str, canon_key: str, config: dict) -> str:
    """One ``complete-instance`` deployment run; raises unless it completed (a failed
    child must not count as done)."""
    from prefect.deployments import run_deployment

    run = run_deployment(deployment, parameters={"store": store, "key": key, "canon_key": canon_key,
                                                 "config": config}, timeout=None,
                         poll_interval=2)
    if run.state is None or not run.state.is_completed():
        raise RuntimeError(f"complete-instance run {run.name} ended {run.state.name if run.state else 'unknown'}")
    return key


# One thread per core by default: in-process completions do not gain from more threads.
# With fanout = "gpu-pool" the threads only wait on child runs: set ZVEC_WORKERS to at
# least the number of GPUs so that every GPU gets work.
WORKERS = worker_threads()


@flow(name="scan", log_prints=True, task_runner=ThreadPoolTaskRunner(max_workers=WORKERS))
def scan_flow(scan: str, out: str, config: dict | None = None, store: str | None = None) -> dict:
    """Complete every parked vehicle of one scan; writes the run directory ``out``.

    First the preflight check (a deployment run on a worker fails here in seconds, with the
    problem in one line: a missing file, an unwritable OUT, a store or weights that are not
    there), then the run, holding OUT's lock so that two runs never write one folder."""
    store = store or default_store()
    with stage("preflight", scan):
        cfg, _ = preflight(scan, out, config or {}, store)
    with run_lock(out):
        return _scan(scan, out, cfg, store)


def _scan(scan: str, out: str, cfg: RunConfig, store: str) -> dict:
    logger = get_run_logger()
    conf = cfg.model_dump()
    st = ArtifactStore(store)
    with stage("load"):
        input_doc = {"path": str(scan), "sha256": file_sha256(scan), "format": format_of(scan)}
        scan_key, _ = _run(load_scan, st, input_doc["sha256"], str(scan))
        input_doc["points"] = st.meta(scan_key)["points"]
    with stage("preprocess", scan):
        pre_key, _ = _run(preprocess_scan, st, stage_key("preprocess", conf["preprocess"], scan_key),
                          scan_key, conf["preprocess"])
    with stage("segment", scan):
        seg_cfg = {"segment": conf["segment"], "filter": conf["filter"]}
        seg_key, _ = _run(segment_scan, st, stage_key("segment", seg_cfg, pre_key), pre_key,
                          conf["segment"], conf["filter"])
        accepted = [i["id"] for i in st.get_json(seg_key, "instances.json")["instances"]
                    if i["status"] == "accepted"]
    logger.info("%d vehicles to complete", len(accepted))
    with stage("normalize"):
        canon = {iid: stage_key("normalize", conf["normalize"], scan_key, seg_key, str(iid))
                 for iid in accepted}
        batch = stage_key("normalize", conf["normalize"], *canon.values())
        state = normalize_instances.with_options(
            refresh_cache=not (st.verify(batch) and all(st.verify(k) for k in canon.values()))
        )(st.url, batch, scan_key, seg_key, canon, conf["normalize"], pre_key, return_state=True)
        canon = {int(k): v for k, v in state.result().items()}
    with stage("complete"):
        progress = create_progress_artifact(0.0, description="vehicles completed")
        vehicles, failed = {}, {}
        futures = {}
        for iid, ck in canon.items():
            meta = st.meta(ck)  # the ground under the vehicle is an input of its completion
            key = stage_key("complete", conf["complete"], meta["points_sha256"], repr(meta.get("ground_y")))
            vehicles[iid] = {"id": iid, "canon_key": ck, "done_key": None, "cache": "miss"}
            if cfg.fanout == "gpu-pool":
                hit = st.verify(key)
                fut = complete_via_deployment.submit(cfg.deployment, st.url, key, ck, conf["complete"])
            else:
                hit = None
                fut = fresh(complete_instance, st, key).submit(st.url, key, ck, conf["complete"])
            futures[fut] = (iid, key, hit)
        for n, fut in enumerate(as_completed(list(futures)), start=1):
            iid, key, hit = futures[fut]
            fut.wait()
            state = fut.state
            if state.is_completed():
                vehicles[iid]["done_key"] = key
                cached = state.name == "Cached" if hit is None else hit
                vehicles[iid]["cache"] = "hit" if cached else "miss"
                vehicles[iid]["seconds"] = st.meta(key).get("seconds")
            else:
                try:
                    fut.result()
                    err = state.message or state.name
                except Exception as exc:  # the vehicle's own error, for the manifest
                    err = f"{type(exc).__name__}: {exc}"
                vehicles[iid]["error"] = err
                failed[iid] = err
                logger.error("vehicle %d failed: %s", iid, err)
            update_progress_artifact(progress, 100.0 * n / max(len(futures), 1))

    stage_seconds = {
        "load": {"seconds": st.meta(scan_key).get("seconds")},
        "preprocess": {"seconds": st.meta(pre_key).get("seconds")},
        "segment": {k: v for k, v in st.meta(seg_key).items()},
        "complete": {"seconds": sum(v.get("seconds") or 0 for v in vehicles.values()),
                     "vehicles": len(vehicles), "failed": len(failed), "fanout": cfg.fanout},
    }
    with stage("write"):
        manifest = write_outputs(st.url, str(out), scan_key, pre_key, seg_key,
                                 [vehicles[i] for i in sorted(vehicles)], conf, input_doc,
                                 stage_seconds)
    create_table_artifact(
        key="zvec-vehicles",
        table=[{"id": d["id"], "status": d["status"], "points": d["n_points"],
                "generated": (d.get("metrics") or {}).get("n_generated"), "cache": d.get("cache"),
                "seconds": (d.get("metrics") or {}).get("seconds"), "reason": d.get("reason")}
               for d in manifest["instances"] if d["status"] != "rejected"],
        description=f"vehicles of {Path(scan).name}",
    )
    s = manifest["summary"]
    create_markdown_artifact(
        key="zvec-summary",
        markdown=(f"# {Path(scan).name}\n\n{s['completed']} completed, {s['failed']} failed, "
                  f"{s['rejected']} rejected; {s['generated_points']:,} points generated; "
                  f"{s['cache_hits']} vehicles from cache.\n\nRun directory: `{out}`"),
    )
    if failed:
        raise VehiclesFailed(failed, manifest)
    return manifest
