"""Machine-readable status for programs and tests; the `say` lines on stderr are for people
and free to change.

A node started with ``--json`` also writes one JSON object per line on stdout for each
thing another program may wait for or check, e.g.
``{"role": "world", "pid": 4242, "event": "joined", "robot": 3}``. Events and their fields:

* world (each with ``t`` and ``robot``, None for the fleet; the run log's events): ``joined``
  / ``left``, ``impair`` (``links``, ``change``), ``unresponsive`` (``tick``, ``waited``:
  lockstep, a member left out), ``watchdog`` (``silence``: real time, a robot stopped),
  ``start`` (``clock``, ``robots``); and last ``end`` (``completed``, ``t``,
  ``ticks``, ``sent``, ``rejected``);
* robot (each with ``robot``, its id): ``world`` (``alive``: the world's token came or
  went), ``senses`` (``silent``, ``timeout``: real time, a world up but silent for
  ``runtime.world_timeout``, and back), ``impair`` (``links``: the senders whose links to
  it changed, None for all; ``change``), ``end`` (``sent``, ``delivered``,
  ``stale_senses``, ``rejected``);
* recorder: ``recording`` (``out``), ``end`` (``received``, ``written``, ``rejected``);
* launch: ``started`` (``child``, ``child_pid``), ``summary`` (``out``, ``code``,
  ``figure``, ``metrics``: as ``zformation analyze --json``); with ``--json`` its world,
  recorder and robots write theirs on the same stdout;
* router: ``listening`` (``endpoints``).
"""

import json
import os
import sys
from typing import Any

_enabled = False


def set_enabled(on: bool) -> None:
    """Write status lines from now on, or stop (the command line's ``--json``)."""
    global _enabled
    _enabled = on


def enabled() -> bool:
    return _enabled


def emit(role: str, event: str, **fields: Any) -> None:
    """One status line on stdout, if enabled."""
    if _enabled:
        line = json.dumps({"role": role, "pid": os.getpid(), "event": event, **fields})
        sys.stdout.write(line + "\n")  # one write: processes that share the pipe don't mix
        sys.stdout.flush()
