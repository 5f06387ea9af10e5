"""Prefect flows: ``scan`` (a whole scan, end to end) and ``complete-vehicles`` (a batch of
vehicles on a GPU worker).

``scan``: preflight → load → preprocess → segment (+ filter) → normalise each vehicle →
complete each vehicle → recompose + metrics + report into the run directory. Completion
fans out in-process (thread pool, default) or as ``gpu_batches`` runs of the
``complete-vehicles`` deployment on the GPU work pool (``fanout = "gpu-pool"``), each
completing its share of the vehicles in one process (a process start and a model load per
batch, not per vehicle), awaited concurrently. A vehicle
whose completion fails fails alone: the scan still recomposes the others, records it as
``failed`` with the error, and then the flow run ends Failed (exit code 1 in the CLI). Every
step is cached by its artifact key, so the next run — or ``prefect flow-run retry`` of the
child — redoes only that vehicle.
"""

from __future__ import annotations

import zvec_core  # noqa: F401  (first: its BLAS thread setting must precede numpy and scipy)

import contextlib
import time
from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)
from prefect.context import FlowRunContext
from prefect.exceptions import TerminationSignal
from prefect.futures import as_completed
from prefect.task_runners import ThreadPoolTaskRunner

from tasks.outputs import write_outputs
from tasks.stages import (
    complete_instance,
    complete_key,
    fresh,
    load_scan,
    normalize_instances,
    preprocess_scan,
    segment_scan,
    stage_key,
)
from zvec_core import interrupt
from zvec_core.config import RunConfig, worker_threads
from zvec_core.errors import InputError, StageError, ZvecError
from zvec_core.io import file_sha256, format_of
from zvec_core.preflight import preflight
from zvec_core.progress import report
from zvec_core.report import summary_markdown
from zvec_core.runlock import run_lock
from zvec_core.store import ArtifactStore, default_store


class VehiclesFailed(RuntimeError):
    """Raised at the end of a scan run whose outputs are written but some vehicles failed."""

    def __init__(self, failed: dict[int, str], manifest: dict):
        self.failed, self.manifest = failed, manifest
        super().__init__(f"{len(failed)} vehicle(s) failed: " +
                         "; ".join(f"{k}: {v}" for k, v in sorted(failed.items())))




@contextlib.contextmanager
def stage(name: str, scan: str | None = None, timeline: dict | None = None):
    """Name the stage that is running (the CLI's progress line reads the log message) and
    turn an unexpected exception in it into :class:`StageError` naming it; bad input
    (:class:`ZvecError`) passes through — a problem of the input with the scan's path when it
    names no file (a setting or a missing model is not the scan's). The stage's wall seconds
    go into ``timeline[name]`` when it ends."""
    interrupt.set_stage(name)  # first: a signal right after the log line names this stage
    get_run_logger().info("stage %s", name)
    t0 = time.perf_counter()
    try:
        yield
    except ZvecError as exc:
        if exc.path is None and scan is not None and isinstance(exc, InputError):
            raise type(exc)(exc.problem, scan) from None
        raise
    except Exception as exc:
        raise StageError(name, exc) from exc
    if timeline is not None:
        timeline[name] = time.perf_counter() - t0


def _task_error(fut) -> str:
    """The error of a task future that did not complete: the vehicle's own exception, for
    the manifest, else its state's message."""
    try:
        fut.result()
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"
    return fut.state.message or fut.state.name


def _run(task_fn, store: ArtifactStore, key: str, *args):
    """Run a cached stage task; returns (key, "hit" | "miss")."""
    state = fresh(task_fn, store, key)(store.url, key, *args, return_state=True)
    return state.result(), ("hit" if state.name == "Cached" else "miss")


@flow(name="complete-vehicles", log_prints=True,
      task_runner=ThreadPoolTaskRunner(max_workers=worker_threads()))
def complete_vehicles_flow(store: str, items: list[dict], config: dict):
    """Complete a batch of canonical vehicles in one process (the GPU pool's deployment).

    ``items``: ``{"id", "key", "canon_key", "force"}`` per vehicle. Each vehicle is its own
    task run (retried on its own, failing alone); the completer, and so any model weights,
    is built once per process (:func:`zvec_core.complete.get_completer` caches it), not once
    per vehicle. Ends Failed, naming the vehicles that failed, if any did: Retry in the UI (or
    ``prefect flow-run retry``) then redoes those only — the others are cache hits — and the
    next scan run takes every result from the store.
    """
    from prefect.states import Failed

    refused = _models_missing(config)
    if refused:  # no GPU or no weights on this worker: one line for the whole batch
        return Failed(message=refused)
    s = ArtifactStore(store)
    futures = {}
    for item in items:
        fn = (complete_instance.with_options(refresh_cache=True) if item.get("force")
              else fresh(complete_instance, s, item["key"]))
        futures[item["id"]] = fn.submit(store, item["key"], item["canon_key"], config)
    failed = {}
    for iid, fut in futures.items():
        fut.wait()
        if not fut.state.is_completed():
            failed[iid] = _task_error(fut)
    if failed:
        return Failed(message="; ".join(f"vehicle {k}: {v}" for k, v in sorted(failed.items())))
    return {str(i["id"]): i["key"] for i in items}


def _models_missing(config: dict) -> str | None:
    """Why this worker cannot run the configured completer's models (the scan's preflight
    ran on another machine), or None."""
    from zvec_core.config import CompleteConfig
    from zvec_core.errors import ModelUnavailableError
    from zvec_core.preflight import genpc_ready

    cfg = CompleteConfig.model_validate(config)
    if cfg.backend != "genpc":
        return None
    try:
        genpc_ready(cfg.genpc)
    except ModelUnavailableError as exc:
        return str(exc)
    return None


@task(name="complete-on-gpu-pool")
def complete_via_deployment(deployment: str, store: str, items: list[dict], config: dict) -> dict:
    """One ``complete-vehicles`` deployment run for a batch; returns ``{id: error}`` for the
    vehicles whose artifact is not in the store afterwards (empty when all completed). The
    store, not the child's state, decides: a child that failed half-way still delivered the
    vehicles it finished."""
    from prefect.deployments import run_deployment

    run = run_deployment(deployment, parameters={"store": store, "items": items, "config": config},
                         timeout=None, poll_interval=1)
    st = ArtifactStore(store)
    state = run.state
    why = (state.message if state is not None and state.message else
           f"{run.name} ended {state.name if state else 'unknown'}")
    errors = {}
    for item in items:
        if not st.verify(item["key"]):
            mine = [p.split(": ", 1)[1] for p in why.split("; ") if p.startswith(f"vehicle {item['id']}: ")]
            errors[item["id"]] = f"{mine[0] if mine else why} (complete-vehicles run {run.name})"
    return errors


# One thread per core by default: in-process completions do not gain from more threads.
# With fanout = "gpu-pool" the threads only wait on child runs: set ZVEC_WORKERS to at
# least the number of GPUs so that every GPU gets work.
WORKERS = worker_threads()


def _set_state(client, run_id, state_type: str, message: str) -> None:
    """Force a flow run's state with one plain request. Plain JSON, not Prefect's pydantic
    models, because this also runs in ``zvec run``'s interrupt clean-up: pydantic builds some
    models on first use under one global lock, and a Ctrl-C can stop the main thread while
    it holds that lock for ever (seen: the clean-up waited on it while the main thread had
    been stopped building an artifact model)."""
    client.request("POST", "/flow_runs/{id}/set_state", path_params={"id": str(run_id)},
                   json={"state": {"type": state_type, "name": state_type.title(),
                                   "message": message}, "force": True}).raise_for_status()


def _cancel_children(client, run_id, message: str) -> list[str]:
    """Ask every unfinished child run of flow run ``run_id`` (the complete-vehicles runs on
    the gpu pool) to cancel; their worker then stops them. Returns the names of those asked."""
    response = client.request("POST", "/flow_runs/filter", json={
        "flow_runs": {"parent_flow_run_id": {"any_": [str(run_id)]}}})
    response.raise_for_status()
    final = {"COMPLETED", "FAILED", "CANCELLED", "CRASHED"}
    asked = [c for c in response.json() if (c.get("state") or {}).get("type") not in final]
    for child in asked:
        _set_state(client, child["id"], "CANCELLING", message)
    return [c["name"] for c in asked]


def _on_cancellation(flow, flow_run, state) -> None:
    """Cancel in the UI / ``prefect flow-run cancel`` of a scan run: the Prefect server does
    not cancel runs started by ``run_deployment``, so the scan cancels its own children, and
    their vehicle tasks stop with their process (DESIGN.md: finished vehicles are in the
    store, the next run continues from there)."""
    from prefect.client.orchestration import get_client
    from prefect.logging.loggers import flow_run_logger

    with get_client(sync_client=True) as client:
        asked = _cancel_children(client, flow_run.id, f"parent scan run {flow_run.name} cancelled")
    if asked:  # the runner calls this outside the run's context: the run's logger by name
        flow_run_logger(flow_run).info("cancelled %d complete-vehicles run(s): %s", len(asked),
                                       ", ".join(asked))


@flow(name="scan", log_prints=True, task_runner=ThreadPoolTaskRunner(max_workers=WORKERS),
      on_cancellation=[_on_cancellation])
def scan_flow(scan: str, out: str, config: dict | None = None, store: str | None = None,
              redo: list[int] | None = None) -> dict:
    """Complete every parked vehicle of one scan; writes the run directory ``out``.

    First the preflight check (a deployment run on a worker fails here in seconds, with the
    problem in one line: a missing file, an unwritable OUT, a store or weights that are not
    there), then the run, holding OUT's lock so that two runs never write one folder."""
    interrupt.rearm()  # zvec run's Ctrl-C/SIGTERM handling over Prefect's (nothing on a worker)
    store = store or default_store()
    with stage("preflight", scan):
        cfg, _ = preflight(scan, out, config or {}, store)
    ctx = FlowRunContext.get()
    run_id = str(ctx.flow_run.id) if ctx is not None and ctx.flow_run is not None else None
    with run_lock(out, run_id) as lock:
        if lock.previous is not None and lock.previous.run not in (None, run_id):
            _report_unfinished(lock.previous.run, out)
        cancel = _canceller(cancel_self=True)

        def stopped() -> None:  # zvec run interrupted: tell the server, then free the lock file
            cancel()
            lock.release_file()  # not reached if the server did not answer in time: then the
            # file keeps this run's id and the next run on OUT reports it (_report_unfinished)

        with interrupt.on_interrupt(stopped):
            try:
                return _scan(scan, out, cfg, store, redo)
            except TerminationSignal:
                # a worker's SIGTERM: Cancel in the UI / `prefect flow-run cancel`. Prefect's
                # task runner then waits for the running tasks, and a complete-on-gpu-pool task
                # waits for its child run: so the children are cancelled now (the Prefect
                # server does not cancel runs started by run_deployment); the on_cancellation
                # hook repeats it for a run killed before it got here.
                with contextlib.suppress(Exception):
                    _canceller(cancel_self=False)()
                raise


def _report_unfinished(run_id: str, out: str) -> None:
    """The run on OUT before this one ended without telling the Prefect server (kill -9, a
    crash, or an interrupt the server did not answer in time): its lock file still names it.
    If the server still shows it unfinished, end it Crashed (Cancelled if it was being
    cancelled) and cancel its children, so that no run stays Running for ever. A run from
    another server (unknown id here) is left alone; nothing here fails the run."""
    from uuid import UUID

    from prefect.client.orchestration import get_client
    from prefect.exceptions import ObjectNotFound

    logger = get_run_logger()
    try:
        with get_client(sync_client=True) as client:
            try:
                previous = client.read_flow_run(UUID(run_id))
            except (ObjectNotFound, ValueError):
                return
            if previous.state is None or previous.state.is_final():
                return
            why = f"ended without reporting (killed or interrupted); found by the next run on {out}"
            state = "CANCELLED" if previous.state.type.value == "CANCELLING" else "CRASHED"
            _set_state(client, previous.id, state, why)
            _cancel_children(client, previous.id, f"parent scan run {previous.name} {why}")
        logger.warning("flow run %s %s: marked %s", previous.name, why, state.title())
    except Exception as exc:  # noqa: BLE001 - bookkeeping of an old run never fails this one
        logger.warning("could not report the earlier run %s on %s: %s", run_id, out, exc)


def _canceller(cancel_self: bool):
    """What cancels this flow run's children on the server — and, for ``zvec run``
    interrupted, ends the run itself Cancelled, not Running forever (``cancel_self``). The
    run's context is read here: ``zvec run``'s clean-up runs in another thread, which does
    not see it."""
    from prefect.client.orchestration import get_client

    ctx = FlowRunContext.get()
    if ctx is None or ctx.flow_run is None:
        return lambda: None
    run_id, client = ctx.flow_run.id, get_client(sync_client=True)

    def cancel() -> None:
        with client:
            if cancel_self:
                _set_state(client, run_id, "CANCELLED", "interrupted (Ctrl-C or SIGTERM)")
            _cancel_children(client, run_id, "parent scan run " + ("interrupted" if cancel_self
                                                                   else "cancelled"))
    return cancel


def _complete(st: ArtifactStore, canon: dict[int, str], conf: dict, cfg: RunConfig,
              redo: set[int], logger) -> tuple[dict, dict]:
    """Complete every vehicle, in threads here or in batches on the GPU pool; returns the
    vehicle records for the outputs and ``{id: error}`` of those that failed."""
    progress = create_progress_artifact(0.0, description="vehicles completed")
    vehicles, failed, items = {}, {}, []
    for iid, ck in canon.items():
        key = complete_key(conf["complete"], st.meta(ck))  # its points, ground and view
        vehicles[iid] = {"id": iid, "canon_key": ck, "done_key": None, "cache": "miss"}
        items.append({"id": iid, "key": key, "canon_key": ck, "force": iid in redo})

    def done(item, cached, error=None):
        v = vehicles[item["id"]]
        if error is None:
            v.update(done_key=item["key"], cache="hit" if cached else "miss",
                     seconds=st.meta(item["key"]).get("seconds"))
        else:
            v["error"] = failed[item["id"]] = error
            logger.error("vehicle %d failed: %s", item["id"], error)

    # done before (artifact in the store, verified): no task run, no child run for these
    hits = {i["id"]: (not i["force"]) and st.verify(i["key"]) for i in items}
    for item in items:
        if hits[item["id"]]:
            done(item, True)
    todo = [i for i in items if not hits[i["id"]]]
    n_done = len(items) - len(todo)
    report("complete", n_done, len(items))
    if cfg.fanout == "gpu-pool":
        batches = [todo[b::cfg.gpu_batches] for b in range(min(cfg.gpu_batches, len(todo)))]
        futures = {complete_via_deployment.submit(cfg.deployment, st.url, batch, conf["complete"]): batch
                   for batch in batches}
        for fut in as_completed(list(futures)):
            batch = futures[fut]
            fut.wait()
            try:
                errors = fut.result()
            except Exception as exc:  # the child run could not even be started
                errors = {i["id"]: f"{type(exc).__name__}: {exc}" for i in batch}
            for item in batch:
                done(item, hits[item["id"]], errors.get(item["id"]))
            n_done += len(batch)
            update_progress_artifact(progress, 100.0 * n_done / max(len(items), 1))
            report("complete", n_done, len(items))
        return vehicles, failed

    futures = {}
    for item in todo:
        fn = complete_instance.with_options(refresh_cache=True)  # the store has no valid result
        futures[fn.submit(st.url, item["key"], item["canon_key"], conf["complete"])] = item
    for fut in as_completed(list(futures)):
        item = futures[fut]
        fut.wait()
        state = fut.state
        if state.is_completed():
            done(item, state.name == "Cached")
        else:
            done(item, False, _task_error(fut))
        n_done += 1
        update_progress_artifact(progress, 100.0 * n_done / max(len(items), 1))
        report("complete", n_done, len(items))
    return vehicles, failed


def _scan(scan: str, out: str, cfg: RunConfig, store: str, redo=None) -> dict:
    logger = get_run_logger()
    conf = cfg.model_dump()
    st = ArtifactStore(store)
    tl: dict[str, float] = {}  # wall seconds of each stage in this run
    with stage("load", timeline=tl):
        input_doc = {"path": str(scan), "sha256": file_sha256(scan), "format": format_of(scan)}
        scan_key, load_cache = _run(load_scan, st, input_doc["sha256"], str(scan))
        input_doc["points"] = st.meta(scan_key)["points"]
        # points the reader dropped (a NaN or infinite coordinate), counted, not hidden
        input_doc["dropped_non_finite"] = st.meta(scan_key).get("dropped_non_finite", 0)
    with stage("preprocess", scan, tl):
        pre_key, pre_cache = _run(preprocess_scan, st, stage_key("preprocess", conf["preprocess"], scan_key),
                          scan_key, conf["preprocess"])
    with stage("segment", scan, tl):
        seg_cfg = {"segment": conf["segment"], "filter": conf["filter"]}
        seg_key, seg_cache = _run(segment_scan, st, stage_key("segment", seg_cfg, pre_key), pre_key,
                          conf["segment"], conf["filter"])
        accepted = [i["id"] for i in st.get_json(seg_key, "instances.json")["instances"]
                    if i["status"] == "accepted"]
    logger.info("%d vehicles to complete", len(accepted))
    with stage("normalize", timeline=tl):
        canon = {iid: stage_key("normalize", conf["normalize"], scan_key, seg_key, str(iid))
                 for iid in accepted}
        batch = stage_key("normalize", conf["normalize"], *canon.values())
        state = normalize_instances.with_options(
            refresh_cache=not (st.verify(batch) and all(st.verify(k) for k in canon.values()))
        )(st.url, batch, scan_key, seg_key, canon, conf["normalize"], pre_key, return_state=True)
        canon = {int(k): v for k, v in state.result().items()}
    with stage("complete", timeline=tl):
        vehicles, failed = _complete(st, canon, conf, cfg, set(redo or ()), logger)
    hits = [v["cache"] == "hit" for v in vehicles.values()]
    caches = {"load": load_cache, "preprocess": pre_cache, "segment": seg_cache,
              "normalize": "hit" if state.name == "Cached" else "miss",
              "complete": "hit" if all(hits) else "miss" if not any(hits) else "partial"}

    stage_seconds = {
        "load": {"seconds": st.meta(scan_key).get("seconds")},
        "preprocess": {"seconds": st.meta(pre_key).get("seconds")},
        "segment": {k: v for k, v in st.meta(seg_key).items()},
        "normalize": {"seconds": tl["normalize"]},  # its artifacts record no compute time
        "complete": {"seconds": sum(v.get("seconds") or 0 for v in vehicles.values()),
                     "vehicles": len(vehicles), "failed": len(failed), "fanout": cfg.fanout},
    }
    for name, doc in stage_seconds.items():  # this run: a cache hit or not, and its wall time
        doc.update(cache=caches[name], wall_seconds=tl[name])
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
    create_markdown_artifact(key="zvec-summary", markdown=summary_markdown(Path(out), manifest),
                             description=f"summary of {Path(scan).name}")
    if failed:
        raise VehiclesFailed(failed, manifest)
    return manifest
