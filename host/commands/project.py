"""`irhs project`: camera-frame rays -> pixels through a calibrated model."""
NAME = "project"
HELP = "project rays (RAYS.csv x,y,z) to pixels u,v through RESULT.json or calib_results.txt"
DESCRIPTION = (
    "Print CSV u,v (u = column, v = row, (0,0) the centre of the top-left pixel) for each ray of "
    "RAYS.csv (header x,y,z). For a RESULT.json the rays are in our camera frame (X along u, Y "
    "along v, looking along +Z); for an OCamCalib calib_results.txt they are in OCamCalib's frame "
    "(x along rows, y along columns, looking along -z) and the projection is OCamCalib's exact "
    "world2cam. Rays with no image print nan,nan.")


def add_arguments(parser):
    parser.add_argument("model", metavar="MODEL", help="RESULT.json or calib_results.txt")
    parser.add_argument("rays", metavar="RAYS.csv", help="CSV with header x,y,z")


def run(args) -> int:
    import sys

    import numpy as np

    from host.calibration.obsio import format_numeric_csv, load_model, parse_numeric_csv, read_text

    model = load_model(args.model)
    cols, _ = parse_numeric_csv(read_text(args.rays), args.rays, ("x", "y", "z"))
    X = np.stack([cols["x"], cols["y"], cols["z"]], -1)
    uv, _valid = model.project(X)
    sys.stdout.write(format_numeric_csv(("u", "v"), uv))
    return 0
