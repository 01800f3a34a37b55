"""`irhs history SERIAL`: a unit's runs, verdicts, coefficient sets and uploads from the store."""
NAME = "history"
HELP = "show a unit's history (runs, verdicts, coefficient sets, uploads)"


def add_arguments(parser):
    parser.add_argument("serial", metavar="SERIAL",
                        help="unit serial; a serial with no runs in the database is an input "
                             "error (exit 2)")
    parser.add_argument("--config", default="station_config/sim.yaml",
                        help="station config (for the database location)")
    parser.add_argument("--database", metavar="FILE", help="SQLite store (overrides the config)")
    parser.add_argument("--json", action="store_true", help="machine-readable output")


def run(args) -> int:
    import json
    import sqlite3
    from pathlib import Path

    from host.errors import InputError
    from host.station.store import Store

    if args.database:
        db = Path(args.database)
    else:
        from host.station.config import load_config

        db = Path(load_config(args.config, check_drivers=False).config.station.database)
    if not db.is_file():
        raise InputError("no results database", path=str(db))
    store = Store(db, readonly=True)        # history only reads: never creates or migrates tables
    try:
        runs = [dict(r) for r in store.runs_of(args.serial)]
        coeffs = [dict(r) for r in store.coefficient_sets_of(args.serial)]
        ups = [dict(r) for r in store.uploads_of(args.serial)]
    except sqlite3.Error as exc:            # a valid SQLite file, but not (all of) our schema
        raise InputError(f"not a results database: {exc}", path=str(db)) from exc
    finally:
        store.close()
    if not runs:
        raise InputError("no runs of this unit in the results database", path=str(db),
                         field="SERIAL", value=args.serial)
    if args.json:
        print(json.dumps({"serial": args.serial, "runs": runs, "coefficient_sets": coeffs,
                          "uploads": ups}, indent=2))
        return 0
    print(f"unit {args.serial}: {len(runs)} run(s)")
    for r in runs:
        why = f"  ({r['failure_step']}: {r['failure_message']})" if r["failure_step"] else ""
        print(f"  {r['start_time'][:19]}  {r['sequence']:<9} {r['outcome'] or 'RUNNING':<8} "
              f"op={r['operator']} run={r['run_id']}{why}")
    if coeffs:
        print("coefficient sets:")
        for c in coeffs:
            print(f"  #{c['id']}  {c['created'][:19]}  run={c['run_id']}  MRE {c['mre_px']:.4f} px  "
                  f"sha256 {c['result_sha256'][:12]}")
    if ups:
        print("uploads:")
        for u in ups:
            print(f"  {u['time'][:19]}  run={u['run_id']}  crc32=0x{u['block_crc32']:08X} "
                  f"slot={u['slot']} seq={u['sequence']} readback={'ok' if u['readback_equal'] else 'DIFF'} "
                  f"committed={'yes' if u['committed'] else 'no'} station={u['station_id']} "
                  f"op={u['operator']}")
    return 0
