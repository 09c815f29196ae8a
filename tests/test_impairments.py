"""Link impairments end to end (issue 4): diagnostics, formation, reproducibility, live changes.

The statistics of the link models themselves are in test_links.py; here the question is
whether what the runs report and do matches the configured impairments. Tolerances of the
statistical checks are 5 standard errors for the sample size of each link (every seed is
fixed, so the checks are deterministic anyway). Multi-process tests give every process its
own free loopback port (`network.world_listen`; `zformation impair` has no --set and gets
the same endpoint through --connect), synchronise on output lines and on messages, with
deadlines, and leave no child behind (the launcher's children are adopted for teardown).
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import queue
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import NO_VIEWER, pick_free_port
from fleet import FIG5, FLEET, IDS, endpoint, events_of, launched, net_set, zf

from zformation.analysis.metrics import compute_metrics, link_diagnostics
from zformation.config import NetworkConfig, load_config
from zformation.control.geometry import obstacle_from_dict
from zformation.net.members import SECRET_ENV
from zformation.net.messages import Command, Impair, LinkReport, MessageError, State, unpack
from zformation.net.zenoh_session import Bus, NetOptions, zenoh_config
from zformation.runlog import RunLog, read_run_log
from zformation.sim.batch import run_batch
from zformation.sim.sweep import METRICS

Z = 5.0  # standard errors allowed in the statistical checks
STARTUP = 30.0  # s for processes to start and find each other on a loaded machine
TRAJECTORY_TOL = 1e-6  # m: lockstep == batch
REPORTS_BEFORE = 1.9  # s: impair once every robot reported its links twice (t = 0.95, 1.95)
FORMED_BAND = 0.1  # m: a formation "is reached" if its final sides are this close to clean

LOSS, DELAY, JITTER = 0.2, 0.1, 0.02  # issue 4: 20 % loss, 100 ± 20 ms (normal)
IMPAIRED = ["links.loss=0.2", 'links.delay="100ms"', 'links.jitter="20ms"',
            'links.distribution="normal"']
COUNTERS = ("received", "dropped", "duplicated", "reordered", "corrupted", "rejected", "used")


# -- helpers ----------------------------------------------------------------------------------
def sets_of(overrides: list[str]) -> list[str]:
    return [arg for item in overrides for arg in ("--set", item)]


def batch(tmp_path: Path, name: str, overrides: list[str]) -> RunLog:
    """A batch run of paper_fig5 in this process (no network), read back from its MCAP;
    without the viewer channels, as the scenario tests' runs (conftest.NO_VIEWER)."""
    out = tmp_path / f"{name}.mcap"
    run_batch(load_config(FIG5, [NO_VIEWER, *overrides]), out)
    return read_run_log(out)


def start_launch(processes, tmp_path: Path, name: str, overrides: list[str], port: int,
                 clock: str = "lockstep"):
    """`zformation launch`; returns the launcher once its six children are started (and
    adopted for teardown), and the run log path."""
    out = tmp_path / f"{name}.mcap"
    launch = processes.start(zf("launch", FIG5, "--out", out, "--clock", clock, "--json",
                                *sets_of(overrides), *net_set(port)), f"launch {name}",
                             cwd=tmp_path)
    launched(processes, launch, STARTUP)
    return launch, out


def lockstep(processes, tmp_path: Path, name: str, overrides: list[str]) -> RunLog:
    launch, out = start_launch(processes, tmp_path, name, overrides, pick_free_port())
    assert launch.wait(120) == 0, launch.text()
    log = read_run_log(out)
    assert not log.truncated
    return log


def link_reports(log: RunLog) -> dict[str, list[dict]]:
    """Every decoded /links report of the log, by topic, in log order; without `delivered`
    (every state that reached the robot, re-sends included: those depend on timing)."""
    return {topic: [{k: v for k, v in unpack(data).items() if k != "delivered"}
                    for _, data in items] for topic, items in log.topic("/links")}


def commands(log: RunLog) -> dict[tuple[int, int], tuple[float, float]]:
    """(robot, tick) -> (v, omega) of every command in the log (re-sends are equal)."""
    out = {}
    for _, items in log.topic("/cmd"):
        for _, data in items:
            cmd = Command.decode(data)
            out[cmd.id, cmd.tick] = cmd.cmd
    return out


def assert_same_trajectory(run: RunLog, reference: RunLog, tol: float = TRAJECTORY_TOL) -> None:
    np.testing.assert_array_equal(run.ticks, reference.ticks)
    assert run.ids == reference.ids
    assert not np.isnan(run.poses).any(), "a tick lacks the truth of some robot"
    gap = np.abs(run.poses[..., :2] - reference.poses[..., :2])
    worst = np.unravel_index(np.argmax(gap), gap.shape)
    assert gap.max() <= tol, (
        f"trajectories differ by {gap.max():.3g} m at tick {run.ticks[worst[0]]}, "
        f"robot {run.ids[worst[1]]}")


def assert_same_reports(run: dict[str, list[dict]], reference: dict[str, list[dict]]) -> None:
    """Same reports: every counter exactly, every float statistic to rounding (1e-12).

    Rounding, not bit equality, because the world process accumulates its clock
    (World.advance: t += dt) while the batch computes t = k dt: report times, and the
    delays and ages derived from them, differ in the last bits (e.g. 0.9500000000000003
    against 0.9500000000000001)."""
    assert sorted(run) == sorted(reference) == [f"zf/{FLEET}/robot/{i}/links" for i in IDS]
    for topic, reports in reference.items():
        assert len(run[topic]) == len(reports), topic
        for got, want in zip(run[topic], reports, strict=True):
            assert got["id"] == want["id"]
            assert got["t"] == pytest.approx(want["t"], rel=0, abs=1e-9)
            assert sorted(got["links"]) == sorted(want["links"])
            for sender, stats in want["links"].items():
                mine = got["links"][sender]
                for key, value in stats.items():
                    where = f"{topic} t={want['t']:.2f} link {sender}: {key}"
                    if key in COUNTERS or value is None:
                        assert mine[key] == value, where
                    else:
                        assert mine[key] == pytest.approx(value, rel=1e-12, abs=1e-12), where


# -- 1. the diagnostics report the configured impairments; lockstep reports the same ------
def test_batch_diagnostics_report_the_configured_loss_and_delay(tmp_path):
    log = batch(tmp_path, "impaired", IMPAIRED)
    links = compute_metrics(log).links
    assert sorted(links) == sorted(f"{j}->{i}" for i in IDS for j in IDS if i != j)
    ticks = load_config(FIG5).ticks
    for name, st in links.items():
        n = st["received"]
        assert n == ticks, (name, st)  # the last report comes after the last tick's offers
        assert st["duplicated"] == st["reordered"] == st["corrupted"] == st["rejected"] == 0
        loss = st["dropped"] / n
        assert abs(loss - LOSS) <= Z * math.sqrt(LOSS * (1 - LOSS) / n), (name, loss)
        delivered = n - st["dropped"]  # every delivered copy had its delay drawn
        # normal jitter, clipped by netem's table at +-4 sigma: mean and std as configured
        assert abs(st["delay_mean"] - DELAY) <= Z * JITTER / math.sqrt(delivered), (name, st)
        assert abs(st["delay_std"] - JITTER) <= Z * JITTER / math.sqrt(2 * delivered), (name, st)
        # the states the control used are at least as old as the link's delay
        assert st["age_mean"] >= DELAY - Z * JITTER / math.sqrt(delivered), (name, st)


@pytest.mark.slow
def test_lockstep_diagnostics_and_truth_equal_the_batch_run(processes, tmp_path):
    """A launch of seven processes in lockstep, 10 s of impaired links (7-8 s here): in
    `-m slow`, with the other impaired lockstep runs below. The quick suite keeps its parts:
    lockstep launches equal batch (test_runtime.py, clean links), and the batch run's
    diagnostics report the configured impairments (test_batch_diagnostics_report...)."""
    overrides = ["scenario.duration=10", *IMPAIRED]
    run = lockstep(processes, tmp_path, "lockstep", overrides)
    reference = batch(tmp_path, "batch", overrides)
    assert_same_trajectory(run, reference)
    assert_same_reports(link_reports(run), link_reports(reference))
    got, want = compute_metrics(run).links, compute_metrics(reference).links
    assert {k: {c: v[c] for c in COUNTERS} for k, v in got.items()} == \
           {k: {c: v[c] for c in COUNTERS} for k, v in want.items()}
    assert all(st["dropped"] > 0 for st in got.values())  # the impairments were applied


@pytest.mark.slow
def test_lockstep_equals_batch_when_ages_reach_the_neighbour_timeout(processes, tmp_path):
    overrides = ["scenario.duration=10", "links.loss=0.5", "runtime.neighbour_timeout=0.25"]
    try:
        run = lockstep(processes, tmp_path, "lockstep", overrides)
    except AssertionError as exc:  # a failed launch is a failure, not the expected one
        raise RuntimeError(f"the lockstep launch failed: {exc}") from exc
    assert_same_trajectory(run, batch(tmp_path, "batch", overrides))


# -- 2. no links, no formation; 30 % loss still forms -------------------------------------
def test_total_loss_prevents_the_formation_and_30_percent_loss_does_not(run, tmp_path):
    """Criterion: with every robot-to-robot link at 100 % loss a robot never hears of the
    others, so each one drives its own offset point onto the goal: the robots collapse on
    it (every final inter-distance below one robot diameter, collisions) and every side or
    diagonal is more than 1 m off the clean run's. With 30 % random loss every final side
    and diagonal stays within FORMED_BAND of the clean run's, with no collision."""
    _, _, clean = run("paper_fig5")  # the session's clean run (test_scenarios.py's too)
    assert clean.collisions == 0 and clean.links is None
    diameter = 2.0 * load_config(FIG5).world.robot_radius
    assert min(clean.final_distances.values()) > 2.0 * diameter  # a formation, not a heap

    cut = compute_metrics(batch(tmp_path, "cut", ["links.loss=1.0"]))
    for name, st in cut.links.items():
        assert st["dropped"] == st["received"] > 0 and st["used"] == 0, (name, st)
    for pair, d in cut.final_distances.items():
        assert d < diameter, (pair, cut.final_distances)
        assert abs(d - clean.final_distances[pair]) > 1.0, (pair, d, clean.final_distances)
    assert cut.collisions > 0
    assert cut.min_inter_robot_distance < diameter

    lossy = compute_metrics(batch(tmp_path, "lossy", ["links.loss=0.3"]))
    assert all(0.0 < st["dropped"] < st["received"] for st in lossy.links.values())
    for pair, d in clean.final_distances.items():
        assert abs(lossy.final_distances[pair] - d) <= FORMED_BAND, (
            pair, lossy.final_distances, clean.final_distances)
    assert lossy.collisions == 0


# -- 3. lockstep runs with impairments are reproducible -----------------------------------
@pytest.mark.slow
def test_lockstep_with_impairments_is_reproducible_and_depends_on_the_seed(processes,
                                                                          tmp_path):
    overrides = ["scenario.duration=10", *IMPAIRED]
    first = lockstep(processes, tmp_path, "first", overrides)
    second = lockstep(processes, tmp_path, "second", overrides)
    np.testing.assert_array_equal(first.ticks, second.ticks)
    np.testing.assert_array_equal(first.times, second.times)
    np.testing.assert_array_equal(first.poses, second.poses)  # bit for bit
    assert link_reports(first) == link_reports(second)  # every float too
    assert commands(first) == commands(second)

    other = lockstep(processes, tmp_path, "seed2", [*overrides, "scenario.seed=2"])
    np.testing.assert_array_equal(other.ticks, first.ticks)
    gap = np.abs(other.poses[..., :2] - first.poses[..., :2]).max()
    assert gap > 1e-3, f"seed 2 gives the trajectory of seed 1 (max gap {gap:.3g} m)"
    dropped = {k: v["dropped"] for k, v in compute_metrics(other).links.items()}
    assert dropped != {k: v["dropped"] for k, v in compute_metrics(first).links.items()}


# -- 4. a live `zformation impair` during a real-time run ---------------------------------
@pytest.mark.slow
@pytest.mark.timeout(180)
def test_live_impair_in_realtime_shows_in_the_log_and_the_diagnostics(processes, tmp_path,
                                                                       monkeypatch):
    monkeypatch.setenv(SECRET_ENV, "live-impair")  # launch's and the operator's
    port = pick_free_port()
    launch, out = start_launch(processes, tmp_path, "realtime", ["scenario.duration=15"],
                               port, clock="realtime")
    launch.wait_event("world", "start", STARTUP, clock="realtime", robots=list(IDS))

    # the run is going once every robot has sent two link reports (after ~2 s of run)
    reports: queue.Queue[LinkReport] = queue.Queue()

    def on_report(key: str, payload: bytes) -> None:
        with contextlib.suppress(MessageError):
            reports.put(LinkReport.decode(payload))

    network = NetworkConfig(world_listen=(endpoint(port),))
    with Bus(zenoh_config(network, NetOptions(mode="client"), "test")) as bus:
        bus.subscribe(f"zf/{FLEET}/robot/*/links", on_report)
        reported: dict[int, float] = {}
        deadline = time.monotonic() + STARTUP
        while len(reported) < len(IDS) or min(reported.values()) < REPORTS_BEFORE:
            left = deadline - time.monotonic()
            assert left > 0, f"link reports so far (robot: last t): {reported}"
            with contextlib.suppress(queue.Empty):
                report = reports.get(timeout=left)
                reported[report.id] = max(report.t, reported.get(report.id, 0.0))

    command = zf("impair", "--fleet", FLEET, "--all", "--loss", "100%",
                 "--connect", endpoint(port))
    impair = subprocess.run(command, capture_output=True, text=True, timeout=30, cwd=tmp_path)
    assert impair.returncode == 0, impair.stderr
    assert "links all of fleet paper: {'loss': '100%'}" in impair.stdout, impair.stdout
    launch.wait_event("world", "impair", 10, links=None, change={"loss": "100%"})
    for i in IDS:
        launch.wait_event("robot", "impair", 10, robot=i, links=None, change={"loss": "100%"})
    stranger = subprocess.run(command, capture_output=True, text=True, timeout=30, cwd=tmp_path,
                              env={k: v for k, v in os.environ.items() if k != SECRET_ENV})
    assert stranger.returncode == 1 and f"export the same {SECRET_ENV}" in stranger.stderr, \
        stranger.stderr  # launch's router refused the put of a shell without its secret
    assert launch.wait(120) == 0, launch.text()

    log = read_run_log(out)
    assert not log.truncated
    recorded = log.raw.messages.get(f"zf/{FLEET}/control/impair", [])
    assert len(recorded) == 1, recorded
    message = Impair.decode(recorded[0][1])
    assert message.links is None and message.change == {"loss": "100%"}
    changes = [e for e in events_of(log) if e.kind == "impair"]
    assert len(changes) == 1, events_of(log)
    assert changes[0].detail == {"links": None, "change": {"loss": "100%"}}
    t_change = changes[0].t
    assert REPORTS_BEFORE < t_change < 13.0, t_change

    for topic, items in link_reports(log).items():
        # margins of simulated time around the change, for messages under way
        before = [r for r in items if r["t"] < t_change - 0.3]
        after = [r for r in items if r["t"] > t_change + 0.5]
        assert before and len(after) >= 2, (topic, t_change, [r["t"] for r in items])
        first, last = after[0], items[-1]
        for sender, st in last["links"].items():
            pre, settled = before[-1]["links"][sender], first["links"][sender]
            where = f"{topic} link {sender}: before {pre}, last {st}"
            assert pre["dropped"] == 0, where  # the run started with perfect links
            # once the change is in, every state is lost: dropped grows with received
            assert (st["dropped"] - settled["dropped"]
                    == st["received"] - settled["received"]), (where, settled)
            assert st["received"] > settled["received"], where
            assert st["dropped"] >= 10 * max(pre["dropped"], 5), where  # 0 -> some hundreds


# -- 5. corrupted states are rejected -------------------------------------------------------
@pytest.fixture(scope="module")
def corrupt_log(tmp_path_factory) -> RunLog:
    """A batch run of paper_fig5 with 20 % corruption on every robot link."""
    return batch(tmp_path_factory.mktemp("corrupt"), "corrupt", ['links.corrupt="20%"'])


def test_corruption_is_counted_and_the_run_completes(corrupt_log):
    log = corrupt_log
    ticks = load_config(FIG5).ticks
    np.testing.assert_array_equal(log.ticks, np.arange(ticks + 1))
    assert not np.isnan(log.poses).any()
    assert [e.kind for e in events_of(log)][-1:] == ["end"]
    p = 0.2
    for name, st in link_diagnostics(log).items():
        n = st["received"]
        assert n == ticks and st["dropped"] == 0, (name, st)
        assert abs(st["corrupted"] / n - p) <= Z * math.sqrt(p * (1 - p) / n), (name, st)
        assert 0 < st["rejected"] <= st["corrupted"], (name, st)


def test_every_single_bit_flip_of_a_state_is_rejected_or_harmless():
    """Whatever one flipped bit (the link's corruption) does to a state, what decodes is the
    state that was sent: the control never acts on corrupted contents."""
    obstacles = (obstacle_from_dict({"type": "circle", "center": [3.8, -1.8], "radius": 0.4}),)
    state = State(2, 17, 0.85, 18, (1.25, -0.5, 0.3), obstacles, (0.1, -0.2), 1.7e9)
    payload = state.encode()
    for index in range(len(payload)):
        for bit in range(8):
            data = bytearray(payload)
            data[index] ^= 1 << bit
            try:
                decoded = State.decode(bytes(data))
            except MessageError:
                continue
            assert decoded == state, (index, bit)


def test_every_corrupted_state_is_rejected(corrupt_log):
    for name, st in link_diagnostics(corrupt_log).items():
        assert st["rejected"] == st["corrupted"] > 0, (name, st)


def test_a_state_whose_crc_key_is_hit_is_rejected():
    """The mechanism of the bug above, on the wire bytes."""
    payload = State(1, 10, 0.5, 11, (1.0, 2.0, 0.3), (), (0.1, 0.2), 0.5).encode()
    data = bytearray(payload)
    data[payload.rindex(b"\xa3crc") + 2] ^= 0x10  # the key's 'r' -> 'b': "cbc"
    assert "cbc" in unpack(bytes(data))
    with pytest.raises(MessageError):
        State.decode(bytes(data))


# -- 6. the sweep ---------------------------------------------------------------------------
def test_sweep_writes_runs_csv_and_figure(tmp_path):
    out = tmp_path / "sweep"
    done = subprocess.run(zf("sweep", FIG5, "--delay", "0,0.2s", "--loss", "0,50%", "--seeds", "1",
                             "--compensation", "none,extrapolate", "--workers", "2",
                             "--out", out, "--set", "scenario.duration=5",
                             *net_set(pick_free_port())),
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "8 runs in" in done.stdout, done.stdout
    with open(out / "metrics.csv", newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = [dict(zip(header, row, strict=True)) for row in reader]
    assert header == ["delay_ms", "loss", "compensation", "seed", *METRICS, "formed", "run"]
    assert len(rows) == 8
    runs = sorted(p.name for p in (out / "runs").iterdir())
    assert runs == sorted(f"{r['run']}.{ext}" for r in rows for ext in ("mcap", "json")), runs
    grid = sorted((float(r["delay_ms"]), float(r["loss"]), r["compensation"], r["seed"])
                  for r in rows)
    assert grid == sorted((d, loss, c, "0") for d in (0.0, 200.0) for loss in (0.0, 0.5)
                          for c in ("none", "extrapolate"))
    for r in rows:
        log = read_run_log(out / "runs" / f"{r['run']}.mcap")
        assert log.config["links"]["delay"] == float(r["delay_ms"]) / 1e3
        assert log.config["links"]["loss"] == float(r["loss"])
        assert log.config["control"]["delay_compensation"] == r["compensation"]
        counted = compute_metrics(log).collisions
        assert int(r["collisions"]) == counted, (r, counted)  # what `analyze` counts in its log
        if float(r["delay_ms"]) == 0 and float(r["loss"]) == 0:
            assert r["formed"] == "True" and counted == 0, r  # the clean run is the reference
        assert r["formed"] in ("True", "False")
    figure = out / "sweep.png"
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(("args", "key"), [
    (["--loss", "2"], "--loss"),
    (["--delay", "x"], "--delay"),
    (["--delay", "0,400"], "--delay"),  # a bare number: which unit? (the message says)
    (["--delay=-5ms"], "--delay"),
    (["--loss", "150%"], "--loss"),
])
def test_bad_sweep_arguments_are_one_line_and_status_2(zformation_main, tmp_path, args, key):
    out = tmp_path / "sweep"
    code, stdout, stderr = zformation_main("sweep", FIG5, *args, "--out", out)
    assert_bad_sweep(code, stdout, stderr, key, out)


def test_bad_sweep_arguments_through_the_real_entry_point(tmp_path):
    out = tmp_path / "sweep"
    done = subprocess.run(zf("sweep", FIG5, "--loss", "150%", "--out", out),
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert_bad_sweep(done.returncode, done.stdout, done.stderr, "--loss", out)


def assert_bad_sweep(code: int, stdout: str, stderr: str, key: str, out: Path) -> None:
    assert code == 2, (stdout, stderr)
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"zformation sweep: error: {key}"), lines
    assert stdout == ""
    assert not out.exists()  # nothing was run
