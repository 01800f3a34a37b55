"""`irhs version`: the station software version (also recorded in every run)."""
NAME = "version"
HELP = "print the station software version"


def add_arguments(parser):
    pass


def run(args) -> int:
    from host import __version__

    print(__version__)
    return 0
