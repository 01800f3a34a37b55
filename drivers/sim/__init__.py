"""Wire-level simulators of the station hardware (run out of process on 127.0.0.1)."""
