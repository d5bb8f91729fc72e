"""The ``counterdrone`` command line.

Every command that measures something accepts ``--json`` and then prints one JSON object as
the last line of its output (the project's command-line contract).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any


def _jsonable(value: Any) -> Any:
    """Floats that JSON cannot hold (inf, NaN) become null; tuples become lists."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def emit_json(obj: dict[str, Any], print_it: bool = True, path: Path | None = None) -> None:
    """Print obj as one JSON line; also write it to path when given (atomically)."""
    text = json.dumps(_jsonable(obj), allow_nan=False)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(text + "\n")
        tmp.replace(path)
    if print_it:
        print(text)


def _cmd_validate_flight(args: argparse.Namespace) -> int:
    from scenarios.validate_flight import check, format_table, validate_flight

    out = validate_flight(args.plot)
    failed = [k for k, ok in check(out).items() if not ok]
    if not args.json:
        print(format_table(out))
        if args.plot is not None:
            print(f"plots written to {args.plot}/")
    if failed:
        print(f"acceptance bounds not met: {', '.join(failed)}", file=sys.stderr)
    emit_json(out, print_it=args.json, path=args.json_out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="counterdrone",
        description="Counter-drone research simulator: JSBSim F450 + PX4-style autopilot.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("validate-flight",
                       help="fly the flight-response validation and print its figures")
    p.add_argument("--json", action="store_true", help="print one JSON object as last line")
    p.add_argument("--plot", type=Path, default=None, metavar="DIR",
                   help="write PNG plots of each manoeuvre (setpoint vs response) to DIR")
    p.add_argument("--json-out", type=Path, default=None, metavar="FILE",
                   help="also write the JSON figures to FILE")
    p.set_defaults(func=_cmd_validate_flight)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
