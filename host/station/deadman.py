"""The dead man's switch: a separate process that drives the safe state when the station process
dies without closing (kill -9, an interpreter crash, an out-of-memory kill).

The station's own safety (the watchdog thread, the deferred signals, the teardowns) cannot act
once its process is gone: the heater supplies would stay powered. So the station starts this
process at start-up (:class:`DeadMan`), in its own session (a kill of the station's process
group does not reach it), with a pipe on its stdin. The first line is the arm message (the text
of the config the station validated, the simulator endpoints, the action timeout, the run directory for the log);
then the process blocks reading the pipe. A normal close writes ``disarm`` and the process exits
without touching the hardware. If the pipe reaches end of file without ``disarm``, the station
process died: the kernel closed its connections, so this process opens its own to the table and
the supplies (``hardware.backup_factory``, the watchdog's second connections) and drives the
safe state (outputs off, axes stopped), with the same SafetyController, then exits. What it did
is appended to ``deadman.log`` in the runs directory.

    python -m host.station.deadman      # started by the station; stdin: the pipe
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

DISARM = "disarm"


def _log(path: Path | None, text: str) -> None:
    line = f"{time.strftime('%Y-%m-%dT%H:%M:%S')} deadman[{os.getpid()}]: {text}\n"
    if path is None:
        sys.stderr.write(line)
        return
    try:
        with open(path, "a", encoding="utf-8") as f:
            f.write(line)
    except OSError:
        sys.stderr.write(line)


def act(arm: dict) -> list[str]:
    """Drive the safe state through new connections; returns the problems (empty: done)."""
    from host.station.config import parse_config
    from host.station.hardware import backup_factory
    from host.station.safety import SafetyController

    cfg = parse_config(arm["config_text"], arm["config_path"], check_drivers=False).config
    try:
        table, supplies = backup_factory(cfg, arm.get("endpoints"))()
    except Exception as exc:  # noqa: BLE001 - report, nothing else can be done from here
        return [f"cannot connect to the table / supplies: {exc}"]
    try:
        return SafetyController(table, supplies,
                                action_timeout_s=float(arm["action_timeout_s"])).safe_state(
            "dead man's switch: the station process died")
    finally:
        for d in [table, *supplies.values()]:
            try:
                d.close()
            except Exception:  # noqa: BLE001 - close every driver
                pass


def main() -> int:
    first = sys.stdin.readline()
    if not first.strip():
        return 0                                  # never armed (the station closed at once)
    arm = json.loads(first)
    log = Path(arm["log"]) if arm.get("log") else None
    for line in sys.stdin:                        # blocks until disarm or end of file
        if line.strip() == DISARM:
            return 0
    problems = act(arm)
    _log(log, "the station process ended without closing: safe state driven" if not problems
         else "the station process ended without closing; safe state problems: "
         + "; ".join(problems))
    return 1 if problems else 0


class DeadMan:
    """The station's handle on its dead man's switch process."""

    def __init__(self, loaded, endpoints: dict | None, action_timeout_s: float, log: Path):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "host.station.deadman"], stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
            text=True, close_fds=True)
        arm = {"config_text": loaded.text, "config_path": str(loaded.path), "endpoints": endpoints,
               "action_timeout_s": action_timeout_s, "log": str(log)}
        self.proc.stdin.write(json.dumps(arm) + "\n")
        self.proc.stdin.flush()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def disarm(self, timeout_s: float = 5.0) -> None:
        """A normal close: the process exits without touching the hardware."""
        try:
            self.proc.stdin.write(DISARM + "\n")
            self.proc.stdin.close()
        except (OSError, ValueError):
            pass
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


if __name__ == "__main__":
    sys.exit(main())
