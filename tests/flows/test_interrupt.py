"""Stopping ``zvec run`` (issue 24): SIGINT and SIGTERM in each stage of a real ``zvec run``
subprocess, then a rerun whose outputs are byte-identical to an uninterrupted run.

The runs talk to one real Prefect server (a temporary server per run would cost ~12 s of
start-up each); one case runs with the temporary server, the one a user gets without
PREFECT_API_URL, to show that it is stopped too. Times to exit are printed, not asserted.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flows.local_prefect import LocalPrefect
from tests.flows.helpers import run_files
from zvec_core.runlock import lock_path
from zvec_core.synth import GarageConfig, make_garage, save_scan

ROOT = Path(__file__).resolve().parents[2]
ZVEC = Path(sys.executable).parent / "zvec"
STAGES = ["preprocess", "segment", "complete", "write"]
LINE = "finished work is kept in the store — rerun to continue"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("interrupt")
    g = make_garage(GarageConfig(seed=5, size=(20.0, 15.0), cars=6, points=600_000,
                                 surface_density=20))
    scan = save_scan(g, d / "g.laz")["scan"]
    with LocalPrefect(d / "prefect") as p:
        env = {**p.env, "ZVEC_LOG_DIR": str(d / "logs-reference")}
        ref = d / "reference"
        res = subprocess.run([str(ZVEC), "run", str(scan), "--out", str(ref), "--store",
                              str(d / "store-reference")], env=env, capture_output=True, text=True)
        assert res.returncode == 0, res.stdout + res.stderr
        yield {"dir": d, "scan": scan, "env": p.env, "reference": ref}


def _outputs(run: Path) -> dict[str, bytes]:
    """Every file of a run directory, the manifest without its timings and cache fields."""
    files = run_files(run)
    doc = json.loads((run / "manifest.json").read_text())
    for inst in doc["instances"]:
        inst.pop("cache", None)
        (inst.get("metrics") or {}).pop("seconds", None)
    doc.pop("stages")
    doc["summary"].pop("cache_hits")
    doc["input"].pop("path")
    doc.pop("store")
    files["manifest.json"] = json.dumps(doc, sort_keys=True).encode()
    return files


def _interrupt(cmd: list[str], env: dict, logs: Path, stage: str, sig: int):
    """Start ``cmd`` in its own process group, send ``sig`` once its log says ``stage``
    started; returns (exit code, seconds to exit, stderr, processes left in its group)."""
    env = {**env, "ZVEC_LOG_DIR": str(logs)}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    deadline = time.monotonic() + 180
    while proc.poll() is None and time.monotonic() < deadline:
        text = "".join(p.read_text(errors="replace") for p in logs.glob("*.log"))
        if f"stage {stage}\n" in text:
            break
        time.sleep(0.01)
    if proc.poll() is not None:
        out, err = proc.communicate()
        raise AssertionError(f"the run ended (exit {proc.returncode}) before stage {stage} was seen:\n"
                             f"{out.decode()[-2000:]}\n{err.decode()[-2000:]}")
    t0 = time.perf_counter()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    seconds = time.perf_counter() - t0
    return proc.returncode, seconds, err.decode(), _group_left(proc.pid)


def _group_left(pgid: int) -> list[str]:
    """Live (not zombie) processes still in the process group, after a short grace."""
    for _ in range(50):
        left = []
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            if int(fields[2]) == pgid and fields[0] != "Z":
                left.append((entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()[:120])
        if not left:
            return []
        time.sleep(0.1)
    return left


def _runs_on(world, out: Path) -> list:
    from prefect.client.orchestration import SyncPrefectClient

    with SyncPrefectClient(world["env"]["PREFECT_API_URL"]) as client:
        return [r for r in client.read_flow_runs() if r.parameters.get("out") == str(out)]


def _strays(*folders: Path) -> list[str]:
    return [str(p) for f in folders if f.exists() for p in f.rglob("*")
            if ".tmp" in p.name or p.name == "INCOMPLETE"]


# each stage gets one of the two signals, each signal half the stages: both go through the
# one handler of zvec_core.interrupt, whatever the stage (every pair took 12 runs, ~4 min)
@pytest.mark.parametrize("stage, sig", [(st, (signal.SIGINT, signal.SIGTERM)[i % 2]) for i, st in enumerate(STAGES)],
                         ids=[f"{st}-{('SIGINT', 'SIGTERM')[i % 2]}" for i, st in enumerate(STAGES)])
def test_signal_in_a_stage_stops_cleanly_and_the_rerun_matches(world, stage, sig):
    d = world["dir"] / f"{stage}-{sig.name}"
    out, store = d / "out", d / "store"
    cmd = [str(ZVEC), "run", str(world["scan"]), "--out", str(out), "--store", str(store)]
    code, seconds, err, left = _interrupt(cmd, world["env"], d / "logs", stage, sig)
    print(f"\n{sig.name} during {stage}: exit {code} after {seconds:.2f} s")
    assert code == 128 + sig, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and LINE in lines[0], err
    # the line names the stage that was running (or, if it finished meanwhile, a later one)
    named = lines[0].split("interrupted during ", 1)[1].split(";")[0]
    assert named in STAGES[STAGES.index(stage):], lines[0]
    assert left == [], left
    assert not (out / "manifest.json").exists()  # nothing in OUT passes for a finished run
    # the store holds only complete artifacts; no temporary file anywhere
    assert [p for p in store.rglob("*") if ".tmp" in p.name] == []
    assert [p for p in out.rglob("*") if ".tmp" in p.name] == [] if out.exists() else True
    mine = _runs_on(world, out)
    assert len(mine) == 1
    if mine[0].state.type.value != "CANCELLED":
        # the server did not answer within the clean-up's time: the lock file kept the run's
        # id, for the rerun to report (CI saw this once, on a loaded machine)
        assert mine[0].state.type.value == "RUNNING"
        assert str(mine[0].id) in lock_path(out).read_text()

    finished = {p: p.stat().st_mtime_ns for p in store.rglob("_artifact.json")}
    res = subprocess.run(cmd, env={**world["env"], "ZVEC_LOG_DIR": str(d / "logs2")},
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    assert _outputs(out) == _outputs(world["reference"])
    assert _strays(out, store) == []
    assert [r.state.type.value for r in _runs_on(world, out) if r.id == mine[0].id] in (
        [["CANCELLED"], ["CRASHED"]])  # never left Running
    assert not lock_path(out).exists()
    # what the interrupted run finished (stages, vehicles) was taken from the store, not redone
    assert {p: p.stat().st_mtime_ns for p in finished} == finished
    if stage != "preprocess":
        assert len(finished) >= 2  # the scan and its cleaned cloud at least


@pytest.mark.parametrize("stage", STAGES)
def test_a_run_killed_is_reported_by_the_next_run(world, tmp_path, stage):
    """kill -9 in each stage (in ``write``: while the run directory is being written) leaves
    the flow run Running on the server and may leave temporaries; the next run on the same
    OUT finds its id in the lock file it left and ends it Crashed, then completes: outputs
    byte-identical to an uninterrupted run, what the killed run finished not redone, no
    stray temporary file in OUT or the store (issue 20)."""
    out, store = tmp_path / "out", tmp_path / "store"
    cmd = [str(ZVEC), "run", str(world["scan"]), "--out", str(out), "--store", str(store)]
    code, _, _, left = _interrupt(cmd, world["env"], tmp_path / "logs", stage, signal.SIGKILL)
    assert code == -signal.SIGKILL and left == []
    (killed,) = _runs_on(world, out)
    assert killed.state.type.value == "RUNNING" and str(killed.id) in lock_path(out).read_text()
    assert not (out / "manifest.json").exists()  # nothing in OUT passes for a finished run
    finished = {p: p.stat().st_mtime_ns for p in store.rglob("_artifact.json")}
    res = subprocess.run(cmd, env={**world["env"], "ZVEC_LOG_DIR": str(tmp_path / "logs2")},
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    states = {r.id: r.state for r in _runs_on(world, out)}
    assert states[killed.id].type.value == "CRASHED"
    assert "ended without reporting" in states[killed.id].message
    assert [s.type.value for i, s in states.items() if i != killed.id] == ["COMPLETED"]
    assert _outputs(out) == _outputs(world["reference"])
    assert not lock_path(out).exists()
    # what the killed process was writing is swept by the rerun's writers
    assert _strays(out, store) == []
    # what it had finished (stages, vehicles) was taken from the store, not redone
    assert {p: p.stat().st_mtime_ns for p in finished} == finished
    if stage != "preprocess":
        assert len(finished) >= 2  # the scan and its cleaned cloud at least


def test_sigterm_stops_the_temporary_prefect_server(world, tmp_path):
    """Without PREFECT_API_URL zvec starts a temporary Prefect server (a uvicorn child
    process); SIGTERM used to leave it running as an orphan."""
    env = {k: v for k, v in world["env"].items() if not k.startswith("PREFECT_API")}
    env["PREFECT_HOME"] = str(tmp_path / "prefect-home")
    out = tmp_path / "out"
    cmd = [str(ZVEC), "run", str(world["scan"]), "--out", str(out), "--store", str(tmp_path / "store")]
    code, seconds, err, left = _interrupt(cmd, env, tmp_path / "logs", "preprocess", signal.SIGTERM)
    print(f"\nSIGTERM during preprocess, temporary server: exit {code} after {seconds:.2f} s")
    assert code == 143 and LINE in err, err
    assert left == [], left


def test_second_signal_exits_at_once(world, tmp_path):
    """A second Ctrl-C while the first one's clean-up runs ends the process at once."""
    out = tmp_path / "out"
    cmd = [str(ZVEC), "run", str(world["scan"]), "--out", str(out), "--store", str(tmp_path / "store")]
    env = {**world["env"], "ZVEC_LOG_DIR": str(tmp_path / "logs")}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    while proc.poll() is None and not any("stage preprocess\n" in p.read_text()
                                          for p in (tmp_path / "logs").glob("*.log")):
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert _group_left(proc.pid) == []
