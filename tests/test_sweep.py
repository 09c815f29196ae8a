"""`zformation sweep` over any config key (sim/grid.py), resumable (sim/sweep.py) and on a
Dask cluster (sim/cluster.py): real batch runs, real processes, a real scheduler."""

from __future__ import annotations

import csv
import json
import signal
import sys
import time
import tomllib
from pathlib import Path

import pytest
from conftest import pick_free_port, pid_alive
from fleet import FIG5, zf

from zformation.runlog import read_run_log
from zformation.sim.grid import toml_value
from zformation.sim.sweep import FORMED_BAND, METRICS

SHORT = ["--set", "scenario.duration=2", "--set", "scenario.settle_time=1"]
FLEET = """\
[scenario]
name = "fleet"
duration = 2.0
settle_time = 1.0

[fleet]
count = 4
spacing = 1.5

[formation]
shape = "grid"
spacing = 2.0
"""


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        return header, [dict(zip(header, row, strict=True)) for row in reader]


def record(out: Path, run: str) -> dict:
    return json.loads((out / "runs" / f"{run}.json").read_text())


def test_a_grid_over_any_key_with_formed_judged_against_its_own_twin(zformation_main,
                                                                     tmp_path):
    out = tmp_path / "sweep"
    code, stdout, stderr = zformation_main(
        "sweep", FIG5, *SHORT, "--grid", "links.delay=0,150ms", "--grid", "control.d=1.5,3",
        "--workers", "2", "--metric", "shape_distortion,min_inter_robot_distance",
        "--out", out)
    assert code == 0, stderr
    assert "4 runs in" in stdout
    header, rows = read_csv(out / "metrics.csv")
    assert header == ["links.delay", "control.d", "seed", *METRICS, "formed", "run"]
    assert [(r["links.delay"], r["control.d"]) for r in rows] == [
        ("0.0", "1.5"), ("0.0", "3.0"), ("0.15", "1.5"), ("0.15", "3.0")]  # first key slowest
    for r in rows:
        log = read_run_log(out / "runs" / f"{r['run']}.mcap")
        assert log.config["links"]["delay"] == float(r["links.delay"])
        assert log.config["control"]["d"] == float(r["control.d"])
        assert float(r["shape_distortion"]) == record(out, r["run"])["metrics"][
            "shape_distortion"]
    twin = {r["control.d"]: record(out, r["run"])["final"] for r in rows[:2]}
    for r in rows:
        final = record(out, r["run"])["final"]
        expected = max(abs(a - b) for a, b in zip(final, twin[r["control.d"]],
                                                  strict=True)) <= FORMED_BAND
        assert r["formed"] == str(expected), r
    # the other d's unimpaired run is no twin: against it no run would have formed
    other = record(out, rows[1]["run"])["final"]
    assert max(abs(a - b) for a, b in zip(record(out, rows[2]["run"])["final"], other,
                                          strict=True)) > FORMED_BAND
    assert (out / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_list_values_the_fleet_size_and_no_twin(zformation_main, tmp_path):
    config = tmp_path / "fleet.toml"
    config.write_text(FLEET)
    out = tmp_path / "sweep"
    code, _, stderr = zformation_main(
        "sweep", config, "--grid", "fleet.count=2,4", "--grid",
        "control.goal=[[8, -3], [9, -4]]", "--set", "links.loss=0.2", "--workers", "2",
        "--out", out)
    assert code == 0, stderr
    header, rows = read_csv(out / "metrics.csv")
    assert header[:3] == ["fleet.count", "control.goal", "seed"]
    assert [(r["fleet.count"], r["control.goal"]) for r in rows] == [
        ("2", "[8.0, -3.0]"), ("2", "[9.0, -4.0]"), ("4", "[8.0, -3.0]"), ("4", "[9.0, -4.0]")]
    for r in rows:
        log = read_run_log(out / "runs" / f"{r['run']}.mcap")
        assert len(log.config["robots"]) == int(r["fleet.count"])
        assert log.config["control"]["goal"] == tomllib.loads(f"v = {r['control.goal']}")["v"]
    assert {r["formed"] for r in rows} == {""}  # lossy links everywhere: no unimpaired twin


@pytest.mark.parametrize(("args", "message"), [
    (["--grid", "control.kpp=0.1"], "control.kpp: unknown key"),
    (["--grid", "control.kp=0.1,-1"], "control.kp=-1"),  # the second value: nothing run
    (["--grid", "obstacles.radius=1,2"], "[[obstacles]] is an array of tables"),
    (["--grid", "robots.pose=[[0, 0, 0]]"], "[[robots]] is an array of tables"),
    (["--grid", "control.goal=[8, -3], [9, -4]"], "not a TOML array"),
    (["--grid", "control.d=3,6"], "control.d=6: "),  # d ≥ c = 5 in this point only
    (["--grid", "fleet.count=2"], "give either [[robots]] or [fleet]"),
    (["--grid", "links.delay=0,1s", "--delay", "0,100ms"], "links.delay is swept twice"),
    (["--grid", "control.kp=0.1,0.1"], "a value given twice"),
    (["--grid", "scenario.seed=1,2", "--seeds", "2"], "--seeds"),
    (["--grid", "control.kp"], "--grid: needs SECTION.KEY=V1,V2"),
    (["--grid", "control.kp=0.1", "--metric", "speed"], "--metric"),
    (["--grid", "control.kp=0.1", "--workers", "0"], "--workers"),
])
def test_a_bad_grid_is_one_line_status_2_and_nothing_run(zformation_main, tmp_path, args,
                                                         message):
    out = tmp_path / "sweep"
    code, stdout, stderr = zformation_main("sweep", FIG5, *args, "--out", out)
    lines = stderr.strip().splitlines()
    assert code == 2 and stdout == "", (stdout, stderr)
    assert len(lines) == 1 and lines[0].startswith("zformation sweep: error: "), lines
    assert message in lines[0], lines
    assert not out.exists()


@pytest.mark.parametrize("text", ["0.1", "-3", "inf", "true", '"a \\"b\\""', "[1, 2.5]",
                                  "[[8, -3], [9.5, -4]]", '{a = 1, "b c" = [true]}'])
def test_toml_value_writes_back_what_toml_reads(text):
    value = tomllib.loads(f"v = {text}")["v"]
    assert tomllib.loads(f"v = {toml_value(value)}")["v"] == value


# -- resuming -------------------------------------------------------------------------------
RESUME_GRID = ["--grid", "control.kp=0.1,0.2,0.3", "--grid", "links.delay=0,100ms",
               "--set", "scenario.duration=3", "--set", "scenario.settle_time=1",
               "--workers", "1"]


def wait_for_runs(out: Path, count: int, timeout: float = 120.0) -> list[Path]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        done = sorted((out / "runs").glob("*.json")) if (out / "runs").exists() else []
        if len(done) >= count:
            return done
        time.sleep(0.05)
    raise AssertionError(f"fewer than {count} runs finished in {timeout:g} s")


@pytest.mark.slow
def test_a_killed_sweep_resumes_to_the_same_metrics(processes, tmp_path):
    """Ctrl-C after two runs (workers stopped, no traceback, how to resume), SIGKILL after
    one more (a run left half-written), then to the end: only the missing runs are made,
    and metrics.csv is the one of a sweep that never stopped."""
    out = tmp_path / "sweep"
    sweep = processes.start(zf("sweep", FIG5, *RESUME_GRID, "--out", out), "sweep")
    wait_for_runs(out, 2)
    workers = {int(p.name.split("-")[-1].split(".")[0])
               for p in (out / "runs").glob("*.partial.mcap")}
    sweep.popen.send_signal(signal.SIGINT)
    assert sweep.wait(30) == 130
    stderr = sweep.text()
    assert "Traceback" not in stderr, stderr
    done = len(list((out / "runs").glob("*.json")))
    assert f"interrupted: {done} of 6 runs done" in stderr and "to resume, run the same " \
        "command: zformation sweep" in stderr, stderr
    assert workers and not any(pid_alive(pid) for pid in workers), workers
    assert not list((out / "runs").glob("*.partial.mcap"))  # the stopped run cleaned up

    sweep = processes.start(zf("sweep", FIG5, *RESUME_GRID, "--out", out), "sweep 2")
    sweep.wait_line(f"6 runs: {done} done before, {6 - done} to run", 60)
    wait_for_runs(out, done + 1)
    sweep.popen.kill()
    sweep.wait(30)
    before = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")}
    assert len(before) < 6

    sweep = processes.start(zf("sweep", FIG5, *RESUME_GRID, "--out", out), "sweep 3")
    assert sweep.wait(180) == 0, sweep.text()
    assert f"6 runs: {len(before)} done before, {6 - len(before)} to run" in sweep.text()
    after = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")}
    assert len(after) == 6 and all(after[name] == t for name, t in before.items())
    assert sorted(p.name for p in (out / "runs").iterdir()) == sorted(
        f"{Path(n).stem}.{ext}" for n in after for ext in ("json", "mcap"))

    fresh = processes.start(zf("sweep", FIG5, *RESUME_GRID, "--workers", "2",
                               "--out", tmp_path / "fresh"), "fresh")
    assert fresh.wait(180) == 0, fresh.text()
    assert (out / "metrics.csv").read_bytes() == (tmp_path / "fresh" / "metrics.csv").read_bytes()


# -- on a Dask cluster ----------------------------------------------------------------------
@pytest.mark.slow
def test_a_sweep_on_a_dask_cluster_equals_the_local_one(processes, tmp_path):
    """A real scheduler and two workers on loopback, one of them killed once a run is
    done (its run under way goes to the other); the runs' results, bit for bit."""
    port = pick_free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "dask"]
    scheduler = processes.start([*dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                 "--no-dashboard"], "scheduler", cwd=tmp_path)
    scheduler.wait_line("Scheduler at", 60)
    workers = [processes.start([*dask, "worker", address, "--host", "127.0.0.1",
                                "--no-dashboard", "--nthreads", "1", "--no-nanny",
                                "--local-directory", str(tmp_path / f"w{k}")],
                               f"worker {k}", cwd=tmp_path) for k in range(2)]
    for w in workers:
        w.wait_line("Registered to", 60)
    grid = [*SHORT, "--grid", "links.delay=0,100ms", "--grid", "control.kp=0.1,0.3"]
    remote = processes.start(zf("sweep", FIG5, *grid, "--dask", address,
                                "--out", tmp_path / "remote"), "sweep --dask", cwd=tmp_path)
    wait_for_runs(tmp_path / "remote", 1)
    workers[0].popen.kill()
    assert remote.wait(180) == 0, remote.text()
    local = processes.start(zf("sweep", FIG5, *grid, "--workers", "2",
                               "--out", tmp_path / "local"), "sweep", cwd=tmp_path)
    assert local.wait(180) == 0, local.text()
    remote_csv = (tmp_path / "remote" / "metrics.csv").read_bytes()
    assert remote_csv == (tmp_path / "local" / "metrics.csv").read_bytes()
    assert len(remote_csv.splitlines()) == 5
