"""Helpers for station tests against the real simulators (table and supplies over their wire
protocols): a trigger-capable event log and the safe-state assertions made on the simulators."""
from __future__ import annotations

import os
import signal
import threading

from host.station.events import EventLog


class TriggerLog(EventLog):
    """An EventLog that runs callbacks on events: ``on(kind, pred, action)``; each fires once."""

    def __init__(self):
        super().__init__(terminal=None)
        self.triggers = []
        self.seen = []

    def on(self, kind, pred, action):
        self.triggers.append([kind, pred, action, False])
        return self

    def emit(self, kind, message="", **data):
        super().emit(kind, message, **data)
        self.seen.append((kind, message, data))
        for t in self.triggers:
            if not t[3] and t[0] == kind and t[1](data):
                t[3] = True
                t[2]()


def sigint_soon(delay_s=0.02):
    threading.Timer(delay_s, os.kill, (os.getpid(), signal.SIGINT)).start()


def assert_sim_safe(control):
    """Asserted on the simulators themselves: every supply output off, both axes stopped."""
    st = control.state()
    on = {ch: h["output_on"] for ch, h in st["heaters"].items()}
    assert not any(on.values()), f"heater outputs still on: {on}"
    assert not st["table"]["moving"], f"table still moving: {st['table']}"
