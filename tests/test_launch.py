"""`zformation launch` cleans up after itself: a launch that fails while starting its fleet
leaves no process behind (its children run in sessions of their own and would outlive it)."""

from __future__ import annotations

import errno
import subprocess
import threading

import pytest
from conftest import pid_alive
from fleet import FIG5

from zformation.config import load_config
from zformation.config.endpoints import NetOptions
from zformation.nodes import launch


def test_a_launch_that_cannot_start_a_robot_stops_what_it_started(tmp_path, free_port,
                                                                    monkeypatch):
    config = load_config(FIG5, [f'network.world_listen=["tcp/127.0.0.1:{free_port}"]'])
    real_popen = subprocess.Popen
    started = []

    def popen(cmd, **kw):  # the machine runs out of processes at the first robot
        if "robot" in cmd:
            raise OSError(errno.EAGAIN, "Resource temporarily unavailable")
        started.append(real_popen(cmd, **kw))
        return started[-1]

    monkeypatch.setattr(launch.subprocess, "Popen", popen)
    launcher = launch.Launcher(config, [str(FIG5), "--set",
                                        f'network.world_listen=["tcp/127.0.0.1:{free_port}"]'],
                               NetOptions(), tmp_path / "run.mcap", "lockstep",
                               threading.Event())
    try:
        with pytest.raises(OSError):
            launcher.run()
        assert [c.role for c in launcher.children] == ["router", "world", "recorder"]
        assert not [c.role for c in launcher.children if pid_alive(c.pid)]
    finally:  # without the clean-up under test, do not leave them to the next tests
        for p in started:
            if p.poll() is None:
                p.kill()
                p.wait()
