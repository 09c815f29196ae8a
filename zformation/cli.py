"""The `zformation` command line: argparse at the edge, one function per command.

Bad input (config, arguments, run logs) prints one line and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

from zformation.config import Config
from zformation.config.endpoints import NetOptions
from zformation.errors import ConfigError, RunLogError
from zformation.net import members
from zformation.nodes import status

EXIT_BAD_INPUT = 2
JSON_HELP = "also write status events as JSON lines on stdout (zformation/nodes/status.py)"


def _config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="scenario TOML file")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.KEY=VALUE", help="override a config value (TOML syntax)")


def _net_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable)")
    p.add_argument("--mode", choices=("peer", "client"), default=None, help="Zenoh mode")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a Zenoh json5 config file; --connect/--listen/--mode override it")


def _ros2_domain_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ros2-domain", type=int, default=None, metavar="N",
                   help="also record the ROS 2 topics of domain N seen over rmw_zenoh "
                        "(keys N/**), as cdr channels with ros2msg schemas (needs the "
                        "'ros2' extra)")


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are one line (no usage block) and exit with status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="zformation",
        description="Consensus formation control of unicycle robots over Zenoh.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("sim", help="batch simulation in one process, writes a run log")
    _config_args(p)
    p.add_argument("--out", default=None, help="run log path (default runs/<name>-<time>.mcap)")
    p.add_argument("--plot", default=None, metavar="FIG.png", help="also write the figure")
    p.add_argument("--lean", action="store_true",
                   help="a lean log for studies: truth, events, obstacles, plans and link "
                        "reports; no robot states, no viewer channels ([log] lean = true)")

    p = sub.add_parser("analyze", help="metrics of a run log")
    p.add_argument("run", help="RUN.mcap")
    p.add_argument("--json", action="store_true", help="print JSON")

    p = sub.add_parser("plot", help="figure of a run log (inter-distances and trajectories)")
    p.add_argument("run", help="RUN.mcap")
    p.add_argument("-o", "--out", required=True, help="FIG.png")

    p = sub.add_parser("export", help="a run log as a rosbag2 for ROS 2 tools (ros2 bag "
                                      "play, rviz2); needs the 'ros2' extra")
    p.add_argument("run", help="RUN.mcap")
    p.add_argument("--rosbag2", required=True, metavar="DIR",
                   help="the rosbag2 directory to write (new or empty): MCAP storage and "
                        "metadata.yaml")

    p = sub.add_parser("world", help="the world process: truth, physics and sensing")
    _config_args(p)
    _net_args(p)
    p.add_argument("--clock", choices=("lockstep", "realtime"), default=None,
                   help="lockstep (default) or realtime; ROS 2 bodies: realtime only")
    p.add_argument("--expect-recorder", action="store_true",
                   help="wait for a recorder before the first tick")
    p.add_argument("--json", action="store_true", help=JSON_HELP)

    p = sub.add_parser("robot", help="one robot process")
    _config_args(p)
    _net_args(p)
    p.add_argument("--id", type=int, required=True, help="robot id")
    p.add_argument("--expect-recorder", action="store_true",
                   help="join (declare the liveliness token) only once a recorder is up")
    p.add_argument("--json", action="store_true", help=JSON_HELP)

    p = sub.add_parser("record", help="record every key of the fleet to MCAP")
    _config_args(p)
    _net_args(p)
    p.add_argument("--out", required=True, help="RUN.mcap")
    _ros2_domain_arg(p)
    p.add_argument("--json", action="store_true", help=JSON_HELP)

    p = sub.add_parser("launch", help="the main job: world, robots and recorder as processes")
    _config_args(p)
    _net_args(p)
    p.add_argument("--out", default=None, help="run log path (default runs/<name>-<time>.mcap)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default=None,
                   help="lockstep (default) or realtime; ROS 2 bodies: realtime only")
    p.add_argument("--no-world", action="store_true",
                   help="no world process: router, robots and recorder only, for ROS 2 "
                        "robots already on the network; ends after scenario.duration")
    p.add_argument("--plot", default=None, metavar="FIG.png",
                   help="figure path (default beside the run log)")
    p.add_argument("--json", action="store_true",
                   help="status events and the summary as JSON lines on stdout")
    p.add_argument("--view", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                   help="also serve the fleet live to Foxglove on ws://127.0.0.1:PORT "
                        "(default 8765)")
    _ros2_domain_arg(p)

    p = sub.add_parser("view", help="serve a running fleet live to Foxglove (WebSocket)")
    _config_args(p)
    _net_args(p)
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on")

    p = sub.add_parser("sweep", help="a study over any config keys: batch runs on all cores "
                                     "or a Dask cluster, resumable; CSV and figure")
    _config_args(p)
    p.add_argument("--grid", dest="axes", action="append", type=lambda t: ("grid", t),
                   metavar="KEY=V1,V2,...",
                   help="an axis of the grid (repeatable; the first is the figure's x, the "
                        "second its curves): any config key, values as --set reads them, "
                        "comma-separated (links.delay=0,100ms,0.2s), or a TOML array of "
                        "them ('control.goal=[[8, -3], [9, -4]]'); arrays of tables "
                        "([[robots]], [[obstacles]]) cannot be swept")
    p.add_argument("--delay", dest="axes", action="append", type=lambda t: ("delay", t),
                   metavar="DELAYS",
                   help="shorthand for links.delay, column delay_ms: delays with a unit as "
                        "in [links] (400ms, 0.4s), comma-separated")
    p.add_argument("--loss", dest="axes", action="append", type=lambda t: ("loss", t),
                   metavar="LOSSES",
                   help="shorthand for links.loss: fractions or percentages (10%%); with no "
                        "axis at all, the delay × loss study: --delay "
                        "0,50ms,100ms,200ms,400ms,800ms --loss 0,0.1,0.3,0.5")
    p.add_argument("--compensation", dest="axes", action="append",
                   type=lambda t: ("compensation", t), metavar="MODES",
                   help="shorthand for control.delay_compensation: none,extrapolate")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="seeds per grid point (scenario.seed + 0 ... N-1)")
    p.add_argument("--out", required=True,
                   help="output directory (with --dask: a path every worker can write)")
    p.add_argument("--metric", default="shape_distortion",
                   help="the metric the figure plots (a column of metrics.csv; "
                        "comma-separated: a panel each)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: cores)")
    p.add_argument("--timeout", type=float, default=None, metavar="SECONDS",
                   help="fail a run that takes longer")
    p.add_argument("--dask", default=None, metavar="ADDRESS",
                   help="run on a Dask distributed scheduler, e.g. tcp://host:8786 (needs "
                        "pip install 'zformation[dask]')")

    p = sub.add_parser("impair", help="change link impairments of a running fleet, live")
    p.add_argument("--fleet", required=True, help="the fleet name (scenario.name)")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--link", action="append", default=[], metavar="FROM-TO",
                       help="a directed robot link, e.g. 1-2 (repeatable)")
    which.add_argument("--all", action="store_true", help="every robot-to-robot link")
    p.add_argument("--clear", action="store_true", help="back to a perfect link first")
    for key in ("delay", "jitter", "distribution", "loss", "duplicate", "reorder", "corrupt",
                "range"):
        p.add_argument(f"--{key}", default=None, help=f"links.{key} (as in [links])")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--mode", choices=("peer", "client"), default="client")
    p.add_argument("--zenoh-config", default=None, metavar="FILE")
    p.add_argument("--no-wait", action="store_true",
                   help="do not wait for the world's acknowledgement (a fleet of ROS 2 "
                        "bodies has no world that gives one)")

    p = sub.add_parser("router", help="a Zenoh router: the hub that `launch` starts, or "
                                      "that of a deployment across machines")
    p.add_argument("config", nargs="?", default=None,
                   help="scenario TOML file: shed floods on its fleet's keys (router-config)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.KEY=VALUE", help="override a config value (TOML syntax)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--zenoh-config", default=None, metavar="FILE")
    p.add_argument("--json", action="store_true", help=JSON_HELP)

    p = sub.add_parser("router-config", help="print the Zenoh router config of a fleet: "
                                             "its listen endpoints and what it sheds "
                                             "(size caps, priorities)")
    _config_args(p)
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (default: the config's network.world_listen)")
    return parser


def default_run_path(name: str) -> Path:
    return Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}.mcap"


def foxglove_hint(config: Config, out: Path) -> str:
    """How to open the run log in Foxglove (or why it has nothing for it)."""
    if config.log.lean:
        return "a lean log ([log] lean = true): no viewer channels, nothing for Foxglove"
    if not config.viewer.enabled:
        return "viewer channels off ([viewer] enabled = false): nothing for Foxglove"
    return (f"to see the run: open {out} in Foxglove (Open local file; layout "
            "docs/foxglove_layout.json) or PlotJuggler; README 'See a run in Foxglove'")


def cmd_sim(args: argparse.Namespace) -> int:
    from zformation.analysis.metrics import compute_metrics, format_summary
    from zformation.config import load_config
    from zformation.runlog import read_run_log
    from zformation.sim.batch import run_batch

    config = load_config(args.config, [*args.overrides, *(["log.lean=true"] if args.lean else [])])
    out = Path(args.out) if args.out else default_run_path(config.scenario.name)
    started = time.perf_counter()
    run_batch(config, out)
    elapsed = time.perf_counter() - started
    print(f"wrote {out} ({config.ticks} ticks of {config.scenario.duration:g} s simulated in "
          f"{elapsed:.2f} s)")
    log = read_run_log(out)
    print(format_summary(compute_metrics(log)))
    print(foxglove_hint(config, out))
    if args.plot:
        from zformation.analysis.plots import plot_run

        print(f"figure: {plot_run(log, args.plot)}")
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from zformation.analysis.metrics import compute_metrics, format_summary
    from zformation.runlog import read_run_log

    log = read_run_log(args.run)
    metrics = compute_metrics(log)
    if args.json:
        out = metrics.to_dict()
        out["truncated"] = log.truncated
        print(json.dumps(out, indent=2))
    else:
        if log.truncated:
            print(f"note: {args.run} is truncated (not finalised); analysed what it holds")
        print(format_summary(metrics))
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from zformation.analysis.plots import plot_run
    from zformation.runlog import read_run_log

    print(f"figure: {plot_run(read_run_log(args.run), args.out)}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from zformation.runlog import read_run_log

    try:
        from zformation.ros2.bag import check_target, export_rosbag2
    except ImportError as exc:
        raise ConfigError("--rosbag2", f"needs the 'ros2' extra ({exc.name} is missing): "
                                       "pip install 'zformation[ros2]'") from None
    out = Path(args.rosbag2)
    check_target(out)  # before reading a long log
    log = read_run_log(args.run, keep_cdr=True)
    if log.truncated:
        print(f"note: {args.run} is truncated (not finalised); exported what it holds")
    print("\n".join(export_rosbag2(log, out).lines()))
    return 0


def _net_options(args: argparse.Namespace) -> NetOptions:
    return NetOptions(connect=tuple(args.connect), listen=tuple(args.listen),
                      mode=getattr(args, "mode", None), zenoh_config=args.zenoh_config)


def _config_passthrough(args: argparse.Namespace) -> list[str]:
    out = [args.config]
    for item in args.overrides:
        out += ["--set", item]
    return out


def run_clock(config: Config, asked: str | None) -> str:
    """The clock of a run: as asked (lockstep by default); a fleet with ROS 2 bodies runs
    in real time, and refuses lockstep (a real robot does not wait)."""
    if not config.ros2_ids:
        return asked or "lockstep"
    if asked == "lockstep":
        raise ConfigError("--clock", f"robots {list(config.ros2_ids)} have a ROS 2 body, "
                                     f"which runs in real time only (a real robot does not "
                                     f"wait): leave --clock out")
    if len(config.ros2_ids) != len(config.ids):
        raise ConfigError("body.kind", "a fleet mixing world and ros2 bodies cannot be run "
                                       "by one world: give every robot the same kind")
    return "realtime"


def _ros2_extra(what: str) -> None:
    """A clear line when the ROS 2 extra (rosbags) is not installed."""
    import importlib.util

    if importlib.util.find_spec("rosbags") is None:
        raise ConfigError("body.kind", f"{what} needs the ROS 2 extra: "
                                       f"pip install 'zformation[ros2]'")


def cmd_world(args: argparse.Namespace) -> int:
    from zformation.config import load_config
    from zformation.nodes.common import open_bus, stop_event

    config = load_config(args.config, args.overrides)
    clock = run_clock(config, args.clock)
    stop = stop_event()
    if config.ros2_ids:
        _ros2_extra("the ROS 2 stand-in world")
        from zformation.nodes.ros2_sim import Ros2SimNode

        with open_bus(config, _net_options(args), "world", members.WORLD) as bus:
            return Ros2SimNode(config, bus, stop, args.expect_recorder).run()
    from zformation.nodes.world import WorldNode

    with open_bus(config, _net_options(args), "world", members.WORLD) as bus:
        return WorldNode(config, bus, clock, stop, args.expect_recorder).run()


def cmd_robot(args: argparse.Namespace) -> int:
    from zformation.config import load_config
    from zformation.nodes.common import open_bus, stop_event
    from zformation.nodes.robot import RobotNode

    config = load_config(args.config, args.overrides)
    if args.id not in config.ids:
        raise ConfigError("--id", f"robot {args.id} is not in the fleet {list(config.ids)}",
                          args.config)
    body = None
    if config.body_of(args.id).kind == "ros2":
        _ros2_extra(f"robot {args.id}'s ROS 2 body")
        from zformation.nodes.ros2_body import Ros2Body

        body = Ros2Body(config, args.id)
    stop = stop_event()
    with open_bus(config, _net_options(args), "robot",
                  members.robot_member(args.id)) as bus:
        return RobotNode(config, args.id, bus, stop, args.expect_recorder, body).run()


def _ros2_tap(config: Config, domain_id: int | None) -> Any:  # Ros2Tap | None, lazily
    """The recorder's ROS 2 tap (None: none) of the domains of the fleet's ROS 2 bodies and
    of --ros2-domain `domain_id`, loaded only then: it needs rosbags, the 'ros2' extra."""
    domains = {config.body_of(rid).domain_id for rid in config.ros2_ids}
    if domain_id is not None:
        if domain_id < 0:
            raise ConfigError("--ros2-domain",
                              f"must be a ROS 2 domain id (>= 0), got {domain_id}")
        domains.add(domain_id)
    if not domains:
        return None
    try:
        from zformation.ros2.tap import Ros2Tap
    except ImportError as exc:
        raise ConfigError("--ros2-domain" if domain_id is not None else "body.kind",
                          f"the recorder's ROS 2 tap needs the 'ros2' extra ({exc.name} is "
                          "missing): pip install 'zformation[ros2]'") from None
    return Ros2Tap(sorted(domains))


def cmd_record(args: argparse.Namespace) -> int:
    from zformation.config import load_config
    from zformation.nodes.common import open_bus, stop_event
    from zformation.nodes.recorder import RecorderNode

    config = load_config(args.config, args.overrides)
    ros2 = _ros2_tap(config, args.ros2_domain)
    stop = stop_event()
    with open_bus(config, _net_options(args), "recorder", members.RECORDER) as bus:
        return RecorderNode(config, bus, Path(args.out), stop, ros2).run()


def cmd_view(args: argparse.Namespace) -> int:
    from zformation.config import load_config
    from zformation.nodes.common import open_bus, stop_event
    from zformation.nodes.view import ViewNode

    config = load_config(args.config, args.overrides)
    if not 0 <= args.port < 65536:
        raise ConfigError("--port", f"must be a TCP port (0..65535), got {args.port}")
    stop = stop_event()
    with open_bus(config, _net_options(args), "view") as bus:
        return ViewNode(config, bus, args.host, args.port, stop).run()


def cmd_launch(args: argparse.Namespace) -> int:
    from zformation.analysis.metrics import compute_metrics, format_summary
    from zformation.config import load_config
    from zformation.net.zenoh_session import zenoh_config
    from zformation.nodes.common import stop_event
    from zformation.nodes.launch import Launcher
    from zformation.runlog import read_run_log

    config = load_config(args.config, args.overrides)
    clock = run_clock(config, args.clock)
    if args.no_world and not config.ros2_ids:
        raise ConfigError("--no-world", "needs robots with a ROS 2 body ([body] kind = "
                                        "\"ros2\"): nothing else drives a world-bodied robot")
    if config.ros2_ids:
        _ros2_extra("a fleet with ROS 2 bodies")
    zenoh_config(config.network, _net_options(args), "world")  # bad endpoints: before any child
    out = Path(args.out) if args.out else default_run_path(config.scenario.name)
    stop = stop_event()
    started = time.monotonic()
    if args.view is not None and not 0 < args.view < 65536:
        raise ConfigError("--view", f"must be a TCP port (1..65535), got {args.view}")
    _ros2_tap(config, args.ros2_domain)  # a bad domain or a missing extra: before any child
    code = Launcher(config, _config_passthrough(args), _net_options(args), out, clock,
                    stop, args.view, world=not args.no_world,
                    ros2_domain=args.ros2_domain).run()
    if not out.exists():
        print(f"zformation launch: no run log was written ({out})", file=sys.stderr)
        return code or 1
    log = read_run_log(out)
    metrics = compute_metrics(log)
    from zformation.analysis.plots import plot_run

    figure = plot_run(log, args.plot or out.with_suffix(".png"))
    if status.enabled():
        status.emit("launch", "summary", out=str(out), code=code, figure=str(figure),
                    metrics=metrics.to_dict())
        return code
    print(f"wrote {out} ({clock} run in {time.monotonic() - started:.1f} s)")
    print(format_summary(metrics))
    print(f"figure: {figure}")
    print(foxglove_hint(config, out))
    return code


def _items(text: str, key: str) -> list[str]:
    items = [v.strip() for v in text.split(",") if v.strip()]
    if not items:
        raise ConfigError(key, f"needs comma-separated values, got {text!r}")
    return items


def _bare_number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def _delays_ms(text: str) -> list[float]:
    """--delay as [links] delay reads it ("400ms", "0.4s"). A bare number other than 0 is
    refused: [links] reads it as seconds, and this option used to read milliseconds."""
    from zformation.config.units import parse_duration

    out = []
    for item in _items(text, "--delay"):
        number = _bare_number(item)
        if number is not None and number != 0.0:
            raise ConfigError("--delay", f"{item!r} has no unit: write {item}ms, or seconds "
                                         f"as {item}s (the units of [links] delay)")
        out.append(0.0 if number is not None else 1e3 * parse_duration(item, "--delay"))
    return out


def _losses(text: str) -> list[float]:
    """--loss as [links] loss reads it: fractions (0.1) or percentages ("10%")."""
    from zformation.config.units import parse_probability

    return [parse_probability(item if (number := _bare_number(item)) is None else number,
                              "--loss") for item in _items(text, "--loss")]


SWEEP_DEFAULTS = [("delay", "0,50ms,100ms,200ms,400ms,800ms"), ("loss", "0,0.1,0.3,0.5"),
                  ("compensation", "none")]


def _sweep_axes(given: list[tuple[str, str]] | None) -> list[Any]:
    """The grid's axes in the order given; the delay × loss study when none is."""
    from zformation.sim.grid import Axis, parse_axis

    axes = []
    for kind, text in given or SWEEP_DEFAULTS:
        if kind == "grid":
            axes.append(parse_axis(text))
        elif kind == "delay":
            delays = _delays_ms(text)
            axes.append(Axis("delay_ms", "links.delay", tuple(repr(d / 1e3) for d in delays),
                             tuple(delays)))
        elif kind == "loss":
            losses = _losses(text)
            axes.append(Axis("loss", "links.loss", tuple(map(repr, losses)), tuple(losses)))
        else:
            comps = tuple(c.strip() for c in text.split(",") if c.strip())
            if not comps or any(c not in ("none", "extrapolate") for c in comps):
                raise ConfigError("--compensation", "must be none and/or extrapolate")
            axes.append(Axis("compensation", "control.delay_compensation", comps, comps))
    return axes


def cmd_sweep(args: argparse.Namespace) -> int:
    import functools
    import shlex

    from zformation.analysis.plots import plot_sweep
    from zformation.sim.grid import build_grid
    from zformation.sim.pool import run_local
    from zformation.sim.sweep import CODE, METRICS, SweepError, done_record, run_sweep

    axes = _sweep_axes(args.axes)
    metrics = [m.strip() for m in args.metric.split(",") if m.strip()]
    if not metrics or any(m not in METRICS for m in metrics):
        raise ConfigError("--metric", f"must be one or more of {', '.join(METRICS)}, "
                                      f"got {args.metric!r}")
    if args.workers is not None and args.workers < 1:
        raise ConfigError("--workers", f"must be at least 1, got {args.workers}")
    if args.timeout is not None and args.timeout <= 0:
        raise ConfigError("--timeout", f"must be positive, got {args.timeout:g}")
    points = build_grid(args.config, args.overrides, axes, args.seeds, CODE)
    if args.dask:
        try:
            from zformation.sim.cluster import run_on_dask
        except ImportError as exc:
            raise ConfigError("--dask", f"needs the dask extra: pip install "
                                        f"'zformation[dask]' ({exc})") from None

        execute = functools.partial(run_on_dask, args.dask, timeout=args.timeout)
    else:
        execute = functools.partial(run_local, workers=args.workers, timeout=args.timeout)
    out = Path(args.out)
    started = time.monotonic()

    def say(line: str) -> None:
        print(f"zformation sweep: {line}", file=sys.stderr, flush=True)

    try:
        rows, ran = run_sweep(points, out, execute, say)
    except KeyboardInterrupt:
        done = len({p.run for p in points if done_record(out, p.run) is not None})
        say(f"interrupted: {done} of {len({p.run for p in points})} runs done (in {out}/runs); "
            f"to resume, run the same command: zformation {shlex.join(args.argv)}")
        return 130
    except SweepError as exc:
        say(f"error: {exc}")
        return 1
    figure = plot_sweep(rows, [a.column for a in axes], metrics, out / "sweep.png",
                        f"{Path(args.config).stem}: {args.seeds} seed(s) per point")
    total = len({p.run for p in points})
    print(f"{ran} runs in {time.monotonic() - started:.0f} s ({total - ran} of {total} done "
          f"before): {out / 'metrics.csv'}, {figure}")
    return 0


IMPAIR_ACK = 3.0  # s for the world to log an impair change as its event


def cmd_impair(args: argparse.Namespace) -> int:
    import contextlib
    import threading
    import tomllib

    from zformation.config import NetworkConfig
    from zformation.config.links import LinkParams, apply_change
    from zformation.net import keys
    from zformation.net.messages import Event, Impair, MessageError
    from zformation.net.zenoh_session import Bus, zenoh_config

    change: dict = {"clear": True} if args.clear else {}
    for key in ("delay", "jitter", "distribution", "loss", "duplicate", "reorder", "corrupt",
                "range"):
        value = getattr(args, key)
        if value is not None:
            try:
                change[key] = tomllib.loads(f"v = {value}")["v"]
            except tomllib.TOMLDecodeError:
                change[key] = value
    if not change:
        raise ConfigError("impair", "nothing to change: give --clear or a link option")
    apply_change(LinkParams(), change)  # validate here, with the same rules as the robots
    links = None
    if not args.all:
        links = []
        for item in args.link:
            src, sep, dst = item.partition("-")
            if not sep or not src.isdigit() or not dst.isdigit() or src == dst:
                raise ConfigError("--link", f"needs FROM-TO robot ids like 1-2, got {item!r}")
            links.append([int(src), int(dst)])
    options = NetOptions(connect=tuple(args.connect), mode=args.mode,
                         zenoh_config=args.zenoh_config)
    acknowledged = threading.Event()

    def on_event(key: str, payload: bytes) -> None:
        with contextlib.suppress(MessageError):
            event = Event.decode(payload)
            if event.kind == "impair" and event.detail.get("change") == change:
                acknowledged.set()

    with Bus(zenoh_config(NetworkConfig(), options, "impair",
                         member=members.Member(args.fleet, members.OPERATOR))) as bus:
        bus.subscribe(keys.world_key(args.fleet, "events"), on_event)
        bus.put(keys.control_key(args.fleet, "impair"), Impair(change, links).encode())
        if args.no_wait:
            time.sleep(0.2)  # let the put leave before the session closes
        elif not acknowledged.wait(IMPAIR_ACK):
            print(f"zformation impair: no world of fleet {args.fleet} acknowledged the change "
                  f"within {IMPAIR_ACK:g} s. Is the fleet running there? A launch's router "
                  f"admits only its own processes: export the same {members.SECRET_ENV} "
                  f"in this shell and in launch's. (A fleet of ROS 2 bodies has no world to "
                  f"acknowledge: use --no-wait.)", file=sys.stderr)
            return 1
    print(f"links {links or 'all'} of fleet {args.fleet}: {change}")
    return 0


def cmd_router_config(args: argparse.Namespace) -> int:
    from zformation.config import load_config
    from zformation.net.shedding import router_config

    config = load_config(args.config, args.overrides)
    command = " ".join(["zformation router-config", args.config,
                        *(f"--set {o}" for o in args.overrides),
                        *(f"--listen {e}" for e in args.listen)])
    print(router_config(config, tuple(args.listen), command, members.fleet_secret()), end="")
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    from zformation.config import NetworkConfig, load_config
    from zformation.net.shedding import interceptors
    from zformation.net.zenoh_session import Bus, listen_endpoints, zenoh_config
    from zformation.nodes.common import say, stop_event

    options = NetOptions(listen=tuple(args.listen), zenoh_config=args.zenoh_config)
    shedding = None
    if args.config is not None:
        shedding = interceptors(load_config(args.config, args.overrides),
                                members.fleet_secret())
    elif args.overrides:
        raise ConfigError("--set", "needs a scenario config file")
    stop = stop_event()
    if shedding and "access_control" in shedding and args.zenoh_config and json.loads(
            zenoh_config(NetworkConfig(), options, "router").get_json("access_control/enabled")):
        # the file's ACL (TLS certificates: robot k on its own keys) is the stricter
        shedding.pop("access_control")
        say("router", f"{members.SECRET_ENV} is set, but {args.zenoh_config}'s access control "
                      f"stays: no members' ACL by Zenoh id on top of it")
    config = zenoh_config(NetworkConfig(), options, "router", shedding)
    with Bus(config):
        endpoints = listen_endpoints(config)
        members_only = shedding is not None and "access_control" in shedding
        say("router", f"Zenoh router listening on {', '.join(endpoints)}"
                      + ("" if shedding is None else f"; shedding floods on the keys of "
                                                     f"fleet {args.config}")
                      + ("; only the fleet's members publish there" if members_only else ""))
        status.emit("router", "listening", endpoints=endpoints, shedding=shedding is not None,
                    members_only=members_only)
        while not stop.wait(0.5):
            pass
    return 0


COMMANDS = {"sim": cmd_sim, "analyze": cmd_analyze, "plot": cmd_plot, "world": cmd_world,
            "robot": cmd_robot, "record": cmd_record, "launch": cmd_launch, "view": cmd_view,
            "router": cmd_router, "router-config": cmd_router_config, "impair": cmd_impair,
            "export": cmd_export,
            "sweep": cmd_sweep}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    status.set_enabled(args.command != "analyze" and getattr(args, "json", False))
    try:
        return COMMANDS[args.command](args)
    except (ConfigError, RunLogError) as exc:
        print(f"zformation {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ConnectionError as exc:
        print(f"zformation {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
