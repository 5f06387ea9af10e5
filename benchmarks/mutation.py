"""Mutation scores of the modules that carry the data contracts (``make mutation``).

    .venv/bin/python -m benchmarks.mutation [MODULE ...] [--workdir DIR] [--max-children N]

Each module is mutated by mutmut (a dev extra, ``pip install mutmut``; not run in CI: it is
slow) against its own test files only, in a copy of the tracked files (the checkout is never
touched), and the table of killed / total is printed as the README shows it. A mutant counts
as killed when a test fails or times out on it; "no tests" (the line is not run by the
module's tests) counts as survived, as it should. ``--show`` prints the diff of every survivor,
to judge which are equivalent.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# module → its own tests (README "Mutation scores")
MODULES: dict[str, list[str]] = {
    "zvec_core/normalize.py": ["tests/zvec_core/test_normalize.py"],
    "zvec_core/recompose.py": ["tests/zvec_core/test_recompose.py", "tests/zvec_core/test_normalize.py"],
    "zvec_core/instances.py": ["tests/zvec_core/test_instances.py", "tests/zvec_core/test_segment.py",
                               "tests/zvec_core/test_segment_hard.py"],
    "zvec_core/metrics.py": ["tests/zvec_core/test_metrics.py"],
    "zvec_core/store.py": ["tests/zvec_core/test_store.py"],
    "zvec_core/io/_las.py": ["tests/zvec_core/test_las.py", "tests/zvec_core/test_io.py"],
    "zvec_core/io/_ply.py": ["tests/zvec_core/test_ply.py", "tests/zvec_core/test_io.py"],
}
KILLED = ("killed", "timeout", "segfault")


def _copy_tracked(dest: Path) -> None:
    """The checkout's files as git sees them (tracked, and new ones not ignored)."""
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT, check=True, capture_output=True).stdout
    for name in filter(None, files.decode().split("\0")):
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)


def _config(module: str, tests: list[str]) -> str:
    items = {
        "source_paths": ["zvec_core"],
        "only_mutate": [module],
        "pytest_add_cli_args_test_selection": tests,
        "pytest_add_cli_args": ["-p", "no:cacheprovider", "-x"],
        # not "fork" (mutmut's default): a child forked from the process that ran the tests
        # inherits lazrs' started thread pool and hangs in LAZ decoding, which mutmut then
        # counts as a kill (a timeout); the fork server forks from a process that ran none
        "process_isolation": "forkserver",
    }
    lines = ["", "[tool.mutmut]"] + [f"{k} = {json.dumps(v)}" for k, v in items.items()]
    return "\n".join(lines) + "\n"


def run_module(module: str, workdir: Path, max_children: int, show: bool) -> dict:
    tests = MODULES[module]
    work = workdir / module.replace("/", "_").removesuffix(".py")
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    _copy_tracked(work)
    with open(work / "pyproject.toml", "a") as f:
        f.write(_config(module, tests))
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    mutmut = [sys.executable, "-m", "mutmut"]
    t0 = time.perf_counter()
    log = work / "mutmut-run.log"
    with open(log, "w") as f:
        res = subprocess.run([*mutmut, "run", "--max-children", str(max_children)], cwd=work, env=env,
                             stdout=f, stderr=subprocess.STDOUT)
    seconds = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"mutmut run failed on {module} (exit {res.returncode}): see {log}")
    subprocess.run([*mutmut, "export-cicd-stats"], cwd=work, env=env, check=True, capture_output=True)
    stats = json.loads((work / "mutants" / "mutmut-cicd-stats.json").read_text())
    results = subprocess.run([*mutmut, "results", "--all", "true"], cwd=work, env=env,
                             capture_output=True, text=True).stdout
    survivors = [ln.split(":")[0].strip() for ln in results.splitlines()
                 if ln.strip() and not any(ln.rstrip().endswith(k) for k in KILLED)]
    if show:
        for name in survivors:
            diff = subprocess.run([*mutmut, "show", name], cwd=work, env=env, capture_output=True, text=True)
            print(f"--- survivor {name}\n{diff.stdout}")
    killed = sum(stats.get(k, 0) for k in KILLED)
    total = stats.get("total", killed)
    return {"module": module, "killed": killed, "total": total, "seconds": seconds, "stats": stats,
            "survivors": survivors}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("modules", nargs="*", help="modules to mutate (default: all of the table)")
    ap.add_argument("--workdir", type=Path, default=None, help="where the copies go (default: a temporary folder)")
    ap.add_argument("--max-children", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--show", action="store_true", help="print the diff of every surviving mutant")
    args = ap.parse_args()
    try:
        import mutmut  # noqa: F401
    except ImportError:
        raise SystemExit("mutmut is not installed: .venv/bin/pip install 'mutmut>=3.8'") from None
    unknown = [m for m in args.modules if m not in MODULES]
    if unknown:
        raise SystemExit(f"unknown module(s) {unknown}: choose from {sorted(MODULES)}")
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="zvec-mutation-"))
    rows = [run_module(m, workdir, args.max_children, args.show) for m in (args.modules or MODULES)]
    print("\n| module | tests | killed / total | score | seconds |\n|---|---|---|---|---|")
    for r in rows:
        tests = ", ".join(Path(t).name for t in MODULES[r["module"]])
        score = r["killed"] / max(r["total"], 1)
        print(f"| `{r['module']}` | {tests} | {r['killed']} / {r['total']} | {score:.0%} | {r['seconds']:.0f} |")
    for r in rows:
        print(f"{r['module']}: {json.dumps(r['stats'])}; survivors: {' '.join(r['survivors']) or 'none'}")


if __name__ == "__main__":
    main()
