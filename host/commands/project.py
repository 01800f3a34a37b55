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

    from host.calibration.obsio import map_csv_through_model

    sys.stdout.write(map_csv_through_model(args.model, args.rays, "project"))
    return 0
