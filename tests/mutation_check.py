"""Does the equivalence suite catch drift between the C inner loop and the Python commander?

Each mutation changes one rule on one side only (a clamp, a bound, a threshold, a type_mask
bit, in inner_loop.c or in commander.py), in a copy of the tracked files; the compiled-loop
tests then run against that copy (``CI=true``, so a missing compiler fails instead of
skipping, with the copy's own build cache). A mutation that no test catches is drift the suite
would let land. Run from the repository root:

    .venv/bin/python tests/mutation_check.py [--json]

Exit status 0 when every mutation made at least one test fail, 1 otherwise. Not collected by
pytest (a minute or two of compiling and testing per mutation); ``make mutation-check``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

TESTS = ("tests/test_inner_loop.py", "tests/test_acro.py", "tests/test_battery.py",
         "tests/test_sensors.py")
"""The suites that compare the compiled loop with the Python reference."""


@dataclass(frozen=True)
class Mutation:
    name: str
    path: str
    old: str
    new: str


MUTATIONS = (
    Mutation("C: the acceleration clamp 1 % wider", "autopilot_emulator/inner_loop.c",
             "double amax = o->max_accel;", "double amax = o->max_accel * 1.01;"),
    Mutation("C: the yaw lead bound 1 % wider", "autopilot_emulator/inner_loop.c",
             "if (fabs(err) > o->yaw_lim) y = wrap_pi(yaw + copysign(o->yaw_lim, err));",
             "if (fabs(err) > o->yaw_lim * 1.01) "
             "y = wrap_pi(yaw + copysign(o->yaw_lim * 1.01, err));"),
    Mutation("C: the land detector's low thrust 1 % higher", "autopilot_emulator/inner_loop.c",
             "if (ground_contact && o->thrust_sp <= low_thrust) return 0;",
             "if (ground_contact && o->thrust_sp <= low_thrust * 1.01) return 0;"),
    Mutation("C: the descent-speed test strict to inclusive", "autopilot_emulator/inner_loop.c",
             "vs[2] > o->lnd_descend_vel)", "vs[2] >= o->lnd_descend_vel)"),
    Mutation("C: the horizontal speed limit 1 % higher", "autopilot_emulator/inner_loop.c",
             "double vmax = o->xy_vel_max;", "double vmax = o->xy_vel_max * 1.01;"),
    Mutation("C: the acceleration fields read the velocity bits",
             "autopilot_emulator/inner_loop.c", "as[i] = m & ign[6 + i] ? nan : sp[6 + i];",
             "as[i] = m & ign[3 + i] ? nan : sp[6 + i];"),
    Mutation("Python: the commander's acceleration clamp 1 % wider",
             "autopilot_emulator/commander.py",
             "a0 if a0 != a0 else min(max(a0, -MAX_ACCEL_M_S2), MAX_ACCEL_M_S2)",
             "a0 if a0 != a0 else min(max(a0, -MAX_ACCEL_M_S2 * 1.01), MAX_ACCEL_M_S2 * 1.01)"),
    Mutation("Python: the commander's yaw lead bound 1 % wider",
             "autopilot_emulator/commander.py",
             "lim = YAW_SP_MAX_LEAD_RAD\n", "lim = YAW_SP_MAX_LEAD_RAD * 1.01\n"),
    Mutation("Python: the commander's descent-speed test strict to inclusive",
             "autopilot_emulator/commander.py",
             "sp.vel[2] > LAND_DESCEND_VEL_M_S", "sp.vel[2] >= LAND_DESCEND_VEL_M_S"),
)


def _copy_tracked(dest: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, check=True,
                           capture_output=True).stdout.decode().split("\0")
    for rel in filter(None, files):
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


def _apply(tree: Path, m: Mutation) -> None:
    path = tree / m.path
    text = path.read_text()
    if text.count(m.old) != 1:
        raise SystemExit(f"mutation {m.name!r}: {m.old!r} occurs {text.count(m.old)} times in "
                         f"{m.path}, not once; update tests/mutation_check.py")
    path.write_text(text.replace(m.old, m.new))


def _run_tests(tree: Path) -> tuple[int, list[str], str]:
    env = dict(os.environ, CI="true", PYTHONPATH=str(tree), XDG_CACHE_HOME=str(tree / ".cache"),
               PYTHONDONTWRITEBYTECODE="1")
    probe = subprocess.run([sys.executable, "-c",
                            "import autopilot_emulator; print(autopilot_emulator.__file__)"],
                           cwd=tree, env=env, capture_output=True, text=True, check=True)
    if not probe.stdout.strip().startswith(str(tree)):
        raise SystemExit(f"the copy's package is not the one imported: {probe.stdout.strip()}")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           "-m", "not slow", *TESTS], cwd=tree, env=env,
                          capture_output=True, text=True)
    failed = sorted(set(re.findall(r"^FAILED (\S+?)(?: - .*)?$", proc.stdout, re.M)))
    tail = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else proc.stderr[-500:]
    return proc.returncode, failed, tail


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="counterdrone-mutation-") as tmp:
        base = Path(tmp) / "base"
        base.mkdir()
        _copy_tracked(base)
        rc, failed, tail = _run_tests(base)
        if rc != 0:
            raise SystemExit(f"the unmutated copy fails its tests ({tail}): {failed}")
        rows.append({"mutation": None, "caught": None, "failed": [], "summary": tail})
        for m in MUTATIONS:
            tree = Path(tmp) / re.sub(r"\W+", "-", m.name).strip("-")
            shutil.copytree(base, tree, ignore=shutil.ignore_patterns(".cache"))
            _apply(tree, m)
            rc, failed, tail = _run_tests(tree)
            rows.append({"mutation": m.name, "file": m.path, "caught": rc != 0 and bool(failed),
                         "failed": failed, "summary": tail})
            if not args.json:
                mark = "caught" if rows[-1]["caught"] else "MISSED"
                print(f"{mark:7s} {m.name}: {', '.join(failed) or tail}", flush=True)
            shutil.rmtree(tree)
    missed = [r["mutation"] for r in rows[1:] if not r["caught"]]
    if args.json:
        print(json.dumps({"tests": list(TESTS), "runs": rows, "missed": missed}, indent=2))
    else:
        print(f"{len(rows) - 1 - len(missed)} of {len(rows) - 1} mutations caught")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
