"""`irhs unproject`: pixels -> unit rays through a calibrated model."""
NAME = "unproject"
HELP = "unproject pixels (PIXELS.csv u,v) to unit rays x,y,z through RESULT.json or calib_results.txt"
DESCRIPTION = (
    "Print CSV x,y,z unit vectors for each pixel of PIXELS.csv (header u,v; u = column, v = row). "
    "For a RESULT.json the rays are in our camera frame (looking along +Z); for an OCamCalib "
    "calib_results.txt in OCamCalib's frame (x rows, y columns, looking along -z), exactly as its "
    "cam2world.")


def add_arguments(parser):
    parser.add_argument("model", metavar="MODEL", help="RESULT.json or calib_results.txt")
    parser.add_argument("pixels", metavar="PIXELS.csv", help="CSV with header u,v")


def run(args) -> int:
    import sys

    import numpy as np

    from host.calibration.obsio import format_numeric_csv, load_model, parse_numeric_csv, read_text

    model = load_model(args.model)
    cols, _ = parse_numeric_csv(read_text(args.pixels), args.pixels, ("u", "v"))
    rays = model.unproject(np.stack([cols["u"], cols["v"]], -1))
    sys.stdout.write(format_numeric_csv(("x", "y", "z"), rays))
    return 0
