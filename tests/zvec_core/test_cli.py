"""The command line: help, info, synth, and one-line errors with exit code 2."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from zvec_core.cli import app, main
from zvec_core.io import read_cloud
from zvec_core.synth import load_truth

runner = CliRunner()


def run_main(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    out = capsys.readouterr()
    return info.value.code, out.out, out.err


def test_help_lists_the_commands():
    import typer.main

    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    commands = set(typer.main.get_command(app).commands)
    # every command that exists works (tests below); later ones are added when they do
    assert commands == {"ablation", "check", "complete", "config", "demo", "eval", "info", "models", "retry",
                        "preprocess", "robustness", "run", "segment", "synth", "synth-vehicle"}
    for command in commands:
        assert command in result.output
        sub = runner.invoke(app, [command, "--help"])
        assert sub.exit_code == 0 and "Usage" in sub.output


def test_synth_then_info(tmp_path, capsys):
    out = tmp_path / "g.laz"
    code, stdout, _ = run_main(
        ["synth", str(out), "--seed", "2", "--cars", "3", "--size", "12x10",
         "--points", "20000", "--outliers", "0.01", "--ramp-slope", "0.02"], capsys)
    assert code == 0, stdout
    assert "3 vehicles" in stdout
    truth = load_truth(out)
    assert len(truth.vehicles) == 3
    assert len(read_cloud(out)) == len(truth.label)
    result = runner.invoke(app, ["info", str(out), "--json"])
    assert result.exit_code == 0
    summary = json.loads(result.output)
    assert summary["points"] == len(truth.label)
    assert summary["las"]["offsets"] == [537000.0, 4813000.0, 110.0]
    assert {"intensity", "gps_time"} <= set(summary["attributes"])
    assert summary["bounds"]["min"][0] == pytest.approx(537000.0, abs=1.0)
    table = runner.invoke(app, ["info", str(out)])
    assert table.exit_code == 0 and "points" in table.output and "gps_time" in table.output


def test_synth_vehicle(tmp_path, capsys):
    out = tmp_path / "car.ply"
    code, stdout, _ = run_main(["synth-vehicle", str(out), "--view", "side", "--points", "2000"],
                               capsys)
    assert code == 0
    assert len(read_cloud(out)) == 2000
    assert len(read_cloud(tmp_path / "car.complete.ply")) > 10_000


@pytest.mark.parametrize(
    "argv,message",
    [
        (["info", "{tmp}/missing.laz"], "missing.laz: no such file"),
        (["info", "{tmp}/bad.ply"], "bad.ply: not a PLY file"),
        (["info", "{tmp}/notes.txt"], "notes.txt: unknown point-cloud format"),
        (["synth", "{tmp}/g.xyz"], "g.xyz: unknown point-cloud format"),
        (["synth", "{tmp}/g.laz", "--size", "ten"], "--size must be 2 numbers"),
        (["synth", "{tmp}/g.laz", "--size", "4x4"], "too small"),
        (["synth", "{tmp}/g.laz", "--noise", "-1"], "bad setting noise"),
        (["synth-vehicle", "{tmp}/c.ply", "--view", "under"], "unknown view"),
        (["preprocess", "{tmp}/missing.laz", "--out", "{tmp}/g.laz"], "missing.laz: no such file"),
        (["run", "{tmp}/bad.ply", "--out", "{tmp}/g"], "bad.ply: not a PLY file"),
        (["run", "{tmp}/bad.ply", "--out", "{tmp}/g", "--completer", "magic"], "complete.backend"),
        (["preprocess", "{tmp}/bad.ply", "--out", "{tmp}/g.laz"], "bad.ply: not a PLY file"),
        (["preprocess", "{tmp}/bad.ply", "--out", "{tmp}/g.laz", "--config", "{tmp}/neg.toml"],
         "bad setting denoise.ror_radius"),
        (["preprocess", "{tmp}/bad.ply", "--out", "{tmp}/g.laz", "--config", "{tmp}/broken.toml"],
         "broken.toml: cannot parse"),
    ],
)
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, argv, message):
    (tmp_path / "bad.ply").write_bytes(b"not a ply\n")
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "neg.toml").write_text("[preprocess.denoise]\nror_radius = -0.2\n")
    (tmp_path / "broken.toml").write_text("[preprocess\n")
    code, stdout, stderr = run_main([a.format(tmp=tmp_path) for a in argv], capsys)
    assert code == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert message in lines[0]
    assert "Traceback" not in stderr + stdout
    assert not list(tmp_path.glob("g.*")) and not (tmp_path / "g").exists()  # nothing half-written


def test_usage_error_exit_2(capsys):
    code, _, stderr = run_main(["info"], capsys)
    assert code == 2
    assert "Missing argument" in stderr


def test_info_on_ply(tmp_path):
    from zvec_core.cloud import PointCloud
    from zvec_core.io import write_cloud

    path = write_cloud(tmp_path / "p.ply", PointCloud(np.eye(3), attributes={"s": np.arange(3.0)}))
    result = runner.invoke(app, ["info", str(path)])
    assert result.exit_code == 0
    out = result.output
    assert re.search(r"format\s+│ ply ", out) and re.search(r"points\s+│ 3 ", out)
    assert re.search(r"x range\s+│ 0\.000 … 1\.000  \(1\.000 m\)", out)
    assert re.search(r"│ s\s+│ float64 │\s+0 │\s+2 │", out)  # the attribute with its range


def test_preprocess_command_writes_cleaned_las(tmp_path, capsys):
    from zvec_core.synth import GarageConfig, make_garage, save_scan

    g = make_garage(GarageConfig(seed=4, size=(14.0, 11.0), cars=4, points=150_000,
                                 surface_density=20))
    scan = save_scan(g, tmp_path / "g.laz")["scan"]
    (tmp_path / "cfg.toml").write_text("[preprocess.band]\nmax_height = 1.5\n")
    out = tmp_path / "clean.laz"
    code, stdout, stderr = run_main(["preprocess", str(scan), "--out", str(out), "--config",
                                     str(tmp_path / "cfg.toml"), "--record",
                                     str(tmp_path / "rec.json")], capsys)
    assert code == 0, stderr
    assert "ground" in stdout and "output" in stdout
    cleaned, original = read_cloud(out), read_cloud(scan)
    rec = json.loads((tmp_path / "rec.json").read_text())
    assert len(cleaned) == rec["counts"]["output"] > 1000
    assert cleaned.meta["las"]["offsets"] == original.meta["las"]["offsets"]
    assert set(cleaned.attributes) == set(original.attributes)
    n = np.asarray(rec["ground"]["normal"])  # the plane is in the input's local frame
    h = (cleaned.world - rec["origin"]) @ n - rec["ground"]["d"]
    assert h.max() <= 1.5 + 1e-3 and h.min() > 0.05 - 1e-3  # band from the config file


def test_segment_then_eval(tmp_path, capsys):
    from zvec_core.synth import GarageConfig, make_garage, save_scan

    g = make_garage(GarageConfig(seed=7, size=(20.0, 15.0), cars=10, points=900_000,
                                 surface_density=20))
    scan = save_scan(g, tmp_path / "g.laz")["scan"]
    out = tmp_path / "seg"
    code, stdout, stderr = run_main(["segment", str(scan), "--out", str(out)], capsys)
    assert code == 0, stderr
    doc = json.loads((out / "segments.json").read_text())
    accepted = [i for i in doc["instances"] if i["status"] == "accepted"]
    assert len(accepted) >= 9
    assert all(i["reason"] for i in doc["instances"] if i["status"] == "rejected")
    for name in ("bev.png", "bev_instances.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    part = read_cloud(out / accepted[0]["files"]["partial"])
    assert "point_index" in part.attributes and "intensity" in part.attributes
    code, stdout, _ = run_main(["eval", str(out), "--truth", str(scan), "--json"], capsys)
    scores = json.loads(stdout)
    assert scores["recall"] >= 0.9 and scores["precision"] >= 0.9 and scores["mean_iou"] > 0.9
    code, _, stderr = run_main(["eval", str(tmp_path), "--truth", str(scan)], capsys)
    assert code == 2 and "not a ZVeC run directory" in stderr


def test_ablation_command(capsys):
    code, stdout, _ = run_main(["ablation", "--instances", "2", "--completer", "none", "--json"], capsys)
    assert code == 0
    table = json.loads(stdout)
    assert set(table) == {"none", "center", "orient", "full"}
    assert set(table["full"]) == {"chamfer_l1", "chamfer_l2", "emd", "sinkhorn"}
    # the identity completer does not depend on the frame: every variant scores the same, as
    # mean and spread over the instances
    for metric, (mean, spread) in table["none"].items():
        assert 0 < mean < 0.5 and spread >= 0, metric
        for variant in ("center", "orient", "full"):
            assert table[variant][metric] == pytest.approx([mean, spread], rel=1e-9), (variant, metric)


def test_complete_and_robustness_commands(tmp_path, capsys):
    from zvec_core.cloud import PointCloud
    from zvec_core.io import write_cloud
    from zvec_core.synth import make_partial_vehicle

    pv = make_partial_vehicle(3, view="side", points=3000)
    src = write_cloud(tmp_path / "car.laz", PointCloud.from_world(
        pv.points + [537000.0, 4813000.0, 100.0],
        attributes={"intensity": np.full(3000, 900, np.uint16)}))
    code, stdout, _ = run_main(["complete", str(src), "--out", str(tmp_path / "done.laz")], capsys)
    assert code == 0
    done, orig = read_cloud(tmp_path / "done.laz"), read_cloud(src)
    flag = done.attributes["completed"]
    assert flag.sum() > 500 and (flag == 0).sum() == len(orig)
    assert np.abs(done.world[flag == 0] - orig.world).max() < 1e-6  # observed points untouched
    assert set(done.attributes["intensity"][flag == 1]) == {900}
    # it says what it made of the vehicle, in metres
    body = re.search(r"body: ([\d.]+) m long \((.+?)\), ([\d.]+) m wide", stdout)
    assert body and abs(float(body[1]) - pv.length) < 0.03 * pv.length and abs(float(body[3]) - pv.width) < 0.03 * pv.width
    assert body[2] == "seen"  # the side view sees the whole length
    assert "(one side and the end faces seen)" in stdout
    # with the ground given (the vehicle stands at z = 0 + 100 m), nothing is generated below it
    code, _, _ = run_main(["complete", str(src), "--out", str(tmp_path / "g.laz"), "--ground", "100"], capsys)
    assert code == 0
    g = read_cloud(tmp_path / "g.laz")
    z = g.world[g.attributes["completed"] == 1, 2]
    assert 100.0 - 0.02 < z.min() < 100.0 + 0.1  # down to the floor (the tyres' far side), not below
    code, stdout, _ = run_main(["robustness", str(src), "--json"], capsys)
    res = json.loads(stdout)
    floor = res.pop("kl_noise_floor")
    assert set(res) == {"0.5", "0.25", "0.1", "0.05", "0.01"} and floor > 0
    assert all(set(v) == {"vs_raw_down", "vs_raw_full", "vs_completed_full", "n"} and v["n"] == 1
               for v in res.values())
    # KL against the full input's completion grows as less of the input is kept
    kl = [res[r]["vs_completed_full"] for r in ("0.5", "0.1", "0.01")]
    assert 0 < kl[0] < kl[1] < kl[2], kl
    # the floor given in world coordinates, as for zvec complete
    code, stdout, _ = run_main(["robustness", str(src), "--ground", "100", "--json"], capsys)
    assert code == 0 and set(json.loads(stdout)) == set(res) | {"kl_noise_floor"}
    # against the true surface (a file in the same world frame): accuracy per ratio
    truth = write_cloud(tmp_path / "truth.ply", PointCloud.from_world(pv.surface + [537000.0, 4813000.0, 100.0]))
    code, stdout, _ = run_main(["robustness", str(src), "--truth", str(truth), "--json"], capsys)
    acc = json.loads(stdout)
    assert code == 0 and 0.5 < acc["full"]["f_score"] <= 1 and acc["full"]["cd_l1"] < 0.1
    assert all(0 < acc[r]["f_score"] <= 1 for r in ("0.5", "0.01"))
    code, stdout, _ = run_main(["robustness", str(src), "--truth", str(truth)], capsys)
    assert code == 0 and "truth" in stdout and "KL noise floor" in stdout
    code, _, err = run_main(["robustness", str(src), "--truth", str(truth), "--truth", str(truth)], capsys)
    assert code == 2 and "--truth given 2 times for 1 inputs" in err


def test_info_shows_crs_records_and_array_dimensions(tmp_path, capsys):
    from tests.las_corpus import make_corpus

    files = dict((p.name, p) for p, _ in make_corpus(tmp_path))
    code, stdout, _ = run_main(["info", str(files["array_extra.las"]), "--json"], capsys)
    assert code in (0, None)
    doc = json.loads(stdout)
    assert doc["crs"]["epsg"] == 32633
    assert doc["attributes"]["Colors"]["dtype"] == "uint8×3"
    assert doc["las"]["extra_dims"]["Colors"] == "3u1"
    code, stdout, _ = run_main(["info", str(files["crs_evlr.laz"])], capsys)
    assert "EPSG:32633 (WGS 84 / UTM zone 33N)" in stdout
    assert "ZVEC_TEST/1000" in stdout and "LASF_Projection/34735" in stdout


def test_an_unexpected_error_is_one_line_naming_the_log(tmp_path, capsys, monkeypatch):
    import zvec_core.io

    def boom(path):
        raise MemoryError("out of memory")

    monkeypatch.setattr(zvec_core.io, "read_cloud", boom)
    monkeypatch.setenv("ZVEC_LOG_DIR", str(tmp_path / "logs"))
    code, stdout, stderr = run_main(["info", str(tmp_path / "x.las")], capsys)
    assert code == 1
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in stdout + stderr
    assert lines[0].startswith("zvec: internal error in info: MemoryError: out of memory (full trace in ")
    log = lines[0].rsplit("full trace in ", 1)[1].rstrip(")")
    assert "Traceback" in open(log).read()


def test_config_show_and_models_status(capsys, tmp_path, monkeypatch):
    from huggingface_hub import constants

    code, stdout, _ = run_main(["config", "show", "--json"], capsys)
    doc = json.loads(stdout)
    assert doc["preprocess"]["planes"]["min_points"] == 100 and doc["segment"]["sam3"]["download"] is False
    (tmp_path / "c.yaml").write_text("segment:\n  resolution: 0.1\n")
    code, stdout, _ = run_main(["config", "show", "--config", str(tmp_path / "c.yaml")], capsys)
    assert "segment.resolution" in stdout and "0.1" in stdout
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf"))
    code, stdout, _ = run_main(["models", "status"], capsys)
    assert "facebook/sam3" in stdout and "xinsir/controlnet-depth-sdxl-1.0" in stdout and "shap-e" in stdout
    code, _, stderr = run_main(["models", "fetch", "gpt"], capsys)
    assert code == 2 and "unknown model 'gpt'; known: sam3" in stderr


def test_info_counts_the_points_it_dropped(tmp_path):
    path = tmp_path / "nan.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 5\nproperty double x\nproperty double y\n"
                    "property double z\nend_header\n1 2 3\nnan 2 3\n4 5 6\n7 inf 9\n1 1 1\n")
    result = runner.invoke(app, ["info", str(path)])
    assert result.exit_code == 0
    assert re.search(r"points\s+│ 3 ", result.output)
    assert re.search(r"dropped\s+│ 2 with NaN or infinite coordinates", result.output)
    result = runner.invoke(app, ["info", str(path), "--json"])
    assert json.loads(result.output)["dropped_non_finite"] == 2


def _commands():
    import typer.main

    def walk(group, prefix=()):
        for name, sub in group.commands.items():
            if hasattr(sub, "commands"):
                yield from walk(sub, prefix + (name,))
            else:
                yield prefix + (name,), sub

    return list(walk(typer.main.get_command(app)))


def test_every_command_has_an_example_that_parses():
    """``--help`` of every command ends its text with an example, and the example is a
    valid command line of that command (its options exist, its values have their types)."""
    import shlex

    commands = _commands()
    assert len(commands) == 16
    for path, command in commands:
        result = runner.invoke(app, [*path, "--help"], terminal_width=200)
        m = re.search(r"Example: (zvec [^\n│]*)", result.output)
        assert result.exit_code == 0 and m, path
        words = shlex.split(m.group(1).strip())
        assert words[1:1 + len(path)] == list(path)
        command.make_context(" ".join(path), words[1 + len(path):])  # raises if it does not parse


def test_config_show_units_and_a_file_with_an_unknown_or_mistyped_key(tmp_path, capsys, monkeypatch):
    from zvec_core import cli

    monkeypatch.setattr(cli.console, "width", 200)  # one line per setting
    code, stdout, _ = run_main(["config", "show"], capsys)
    assert code in (0, None)
    assert re.search(r"preprocess\.planes\.ransac_threshold +│ 0\.02 +│ m +│ RANSAC inlier distance", stdout)
    assert re.search(r"preprocess\.planes\.ransac_iterations +│ 500 +│ +│ RANSAC hypotheses", stdout)
    (tmp_path / "bad.toml").write_text("[segment]\nresolutoin = 0.1\n")
    code, stdout, stderr = run_main(["config", "show", "--config", str(tmp_path / "bad.toml")], capsys)
    assert code == 2 and stderr.count("\n") == 1 and "unknown setting segment.resolutoin" in stderr
    assert str(tmp_path / "bad.toml") in stderr
    (tmp_path / "bad.yaml").write_text("filter:\n  h_min: tall\n")
    code, _, stderr = run_main(["config", "show", "--config", str(tmp_path / "bad.yaml")], capsys)
    assert code == 2 and stderr.count("\n") == 1 and "bad setting filter.h_min" in stderr


def test_run_progress_is_plain_lines_off_a_terminal_and_silent_when_quiet(capsys):
    """Off a terminal (a CI log) the run's progress is plain lines: one per stage, and a
    bar's line at the start and at each quarter; --quiet prints none of it."""
    import logging
    from pathlib import Path

    from zvec_core import cli
    from zvec_core.progress import report

    def record(msg):
        return logging.makeLogRecord({"msg": msg, "levelno": logging.INFO, "name": "prefect.flow_runs"})

    cli._VERBOSITY["level"] = 1
    with cli._RunProgress(Path("g.laz"), "running the scan flow") as display:
        display.emit(record("stage preprocess"))
        for done in range(11):
            report("complete", done, 10)
        display.emit(record("vehicle 3 failed"))  # other records: not shown
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "running the scan flow…"
    assert re.fullmatch(r"\[ +\d+\.\d s\] g\.laz: preprocessing", lines[1])
    assert [ln.strip() for ln in lines[2:]] == [f"vehicles completed: {n} of 10" for n in (0, 3, 5, 8, 10)]
    # on a terminal: a rich display with a bar per task, M/N counts (drawn into a buffer here)
    import io

    from rich.console import Console

    screen = io.StringIO()
    terminal = Console(file=screen, force_terminal=True, width=120, color_system=None)
    original, cli.console = cli.console, terminal
    try:
        with cli._RunProgress(Path("g.laz"), "running") as display:
            assert display.live
            display.emit(record("stage complete"))
            report("read", 3_000_000, 3_000_000)
            for done in range(11):
                report("complete", done, 10)
    finally:
        cli.console = original
    drawn = screen.getvalue()
    assert "g.laz: completing the vehicles" in drawn
    assert re.search(r"vehicles completed .*10/10", drawn) and re.search(r"points read .*3000000/3000000", drawn)
    cli._VERBOSITY["level"] = 0
    try:
        with cli._RunProgress(Path("g.laz"), "running") as display:
            display.emit(record("stage preprocess"))
            report("complete", 10, 10)
    finally:
        cli._VERBOSITY["level"] = 1
    assert capsys.readouterr().out == ""
