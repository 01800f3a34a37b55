"""`irhs unproject`: pixels -> unit rays through a calibrated model."""
NAME = "unproject"
HELP = "unproject pixels (PIXELS.csv u,v) to unit rays x,y,z through RESULT.json or calib_results.txt"
DESCRIPTION = (
    "Print CSV x,y,z unit vectors for each pixel of PIXELS.csv (header u,v; u = column, v = row). "
    "For a RESULT.json the rays are in our camera frame (looking along +Z); for an OCamCalib "
    "calib_results.txt in OCamCalib's frame (x rows, y columns, looking along -z), exactly as its "
    "cam2world. A pixel with no finite unit ray (far outside the model's range, e.g. u = 1e308) "
    "prints nan,nan,nan, as `irhs project` prints nan,nan for a ray with no image. A RESULT.json "
    "model is refused (exit 2) when a key is unknown, a0 <= 0, or its field angle is not finite "
    "and increasing over the image (firmware/PROTOCOL.md model-shape rule).")


def add_arguments(parser):
    parser.add_argument("model", metavar="MODEL", help="RESULT.json or calib_results.txt")
    parser.add_argument("pixels", metavar="PIXELS.csv", help="CSV with header u,v")


def run(args) -> int:
    import sys

    from host.calibration.obsio import map_csv_through_model

    sys.stdout.write(map_csv_through_model(args.model, args.pixels, "unproject"))
    return 0
