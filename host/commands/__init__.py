"""`irhs` subcommands, one module each (see host.cli for the contract)."""
