"""How long the preflight takes to refuse each problem (issue 22's target: ≤ 5 s each).

    .venv/bin/python -m benchmarks.preflight

Runs `zvec` as a user would (a fresh process each time, imports included) on a small scan
for each row of the issue's table and each check, and prints seconds and the ratio to 5 s.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGET_S = 5.0


def main() -> None:
    import laspy
    import numpy as np

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        header = laspy.LasHeader(version="1.4", point_format=6)
        las = laspy.LasData(header)
        rng = np.random.default_rng(0)
        las.x, las.y, las.z = rng.uniform(0, 10, 5000), rng.uniform(0, 10, 5000), rng.normal(0, 0.01, 5000)
        scan = d / "scan.las"
        las.write(str(scan))
        (d / "file").write_text("x")
        (d / "bad.yaml").write_text("segment:\n  colour: red\n")
        (d / "ok.yaml").write_text("segment:\n  backend: classical\n")
        # S3 at a closed loopback port with dummy credentials: nothing leaves this machine
        env = {**os.environ, "HF_HUB_CACHE": str(d / "hf"), "ZVEC_STORE": str(d / "store"),
               "HF_HUB_OFFLINE": "1", "FSSPEC_S3_ENDPOINT_URL": "http://127.0.0.1:9",
               "AWS_ACCESS_KEY_ID": "x", "AWS_SECRET_ACCESS_KEY": "x",
               "AWS_EC2_METADATA_DISABLED": "true", "AWS_DEFAULT_REGION": "us-east-1"}
        cases = [
            ("sam3, weights absent", ["run", scan, "--out", d / "o", "--segmenter", "sam3"]),
            ("OUT is a file", ["run", scan, "--out", d / "file"]),
            ("store s3:// (driver or bucket)", ["run", scan, "--out", d / "o", "--store", "s3://bucket/zvec"]),
            ("config: unknown key", ["run", scan, "--out", d / "o", "--config", d / "bad.yaml"]),
            ("missing scan", ["run", d / "none.las", "--out", d / "o"]),
            ("zvec check, all fine (YAML)", ["check", scan, "--out", d / "o", "--config", d / "ok.yaml"]),
        ]
        print("| case | exit | seconds | ratio to 5 s |\n|---|---|---|---|")
        for name, args in cases:
            t0 = time.perf_counter()
            res = subprocess.run([sys.executable, "-m", "zvec_core.cli", *map(str, args)],
                                 capture_output=True, text=True, env=env)
            dt = time.perf_counter() - t0
            print(f"| {name} | {res.returncode} | {dt:.2f} | {dt / TARGET_S:.2f} |")


if __name__ == "__main__":
    main()
