"""Hardware role interfaces, real drivers and their wire-level simulators.

Sequences import the role interfaces from :mod:`drivers.interfaces` and get concrete drivers from
:func:`drivers.registry.create`; they never import a driver module directly. This package never
imports ``sequences`` or ``reports``.
"""
