"""`irhs export-ocam`: write a calibration result as an OCamCalib calib_results.txt."""
NAME = "export-ocam"
HELP = "export RESULT.json as an OCamCalib calib_results.txt"
DESCRIPTION = (
    "Convert RESULT.json's polynomial model to OCamCalib's calib_results.txt (exact: OCamCalib "
    "frame x = our Y (rows), y = our X (columns), z = -Z; centre (row, col) = (v0, u0); affine "
    "c = 1/k, d = 0, e = s/k; ss_i = -a_i k^(1-i)), with a world2cam inverse polynomial fitted "
    "like OCamCalib's findinvpoly to within --max-err-px.")


def add_arguments(parser):
    parser.add_argument("result", metavar="RESULT.json", help="calibration result")
    parser.add_argument("--out", required=True, metavar="calib_results.txt", help="output file")
    parser.add_argument("--max-err-px", type=float, default=1e-3,
                        help="max error of the fitted inverse polynomial, px (default 0.001)")


def run(args) -> int:
    from pathlib import Path

    from host.calibration.models import fit_invpol, scaramuzza_to_ocam
    from host.calibration.obsio import format_ocam_txt, parse_result_json, read_text
    from host.errors import InputError

    if not args.max_err_px > 0:
        raise InputError("must be > 0", field="--max-err-px", value=args.max_err_px)
    out = Path(args.out)
    if not out.parent.exists():
        raise InputError("directory does not exist", path=str(out.parent), field="--out")
    model, _ = parse_result_json(read_text(args.result), args.result)
    ocam = scaramuzza_to_ocam(model)
    invpol, err = fit_invpol(ocam, args.max_err_px)
    ocam = scaramuzza_to_ocam(model, invpol)
    out.write_text(format_ocam_txt(ocam), encoding="utf-8")
    print(f"wrote {out} (invpol degree {len(invpol) - 1}, max error {err:.2e} px)")
    return 0
