"""The station: config, sequence engine, safety, journal and results store (issue 6)."""
