"""Wire-level simulators of the station hardware (run out of process on 127.0.0.1).

Entry points: :func:`drivers.sim.launcher.start_simulators` (spawn the host, get endpoints and a
control client), :class:`drivers.sim.config.SimConfig`; the world accessors and the device-kind
registry are described in drivers/sim/README.md.
"""
