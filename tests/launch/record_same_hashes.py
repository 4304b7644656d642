"""Record test_same_hashes' cases on this CPU.

    python tests/launch/record_same_hashes.py LABEL     (e.g. "epyc-avx2 (2026-12-18)")

Adds this machine's exact hashes under LABEL (unless a recorded machine already has them),
writes each case's portable fingerprint where it is missing, and where one is present prints
how far this machine is from it (it is the yardstick: never rewritten by a second machine).
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent.parent), str(HERE.parent), str(HERE)]

from conftest import ToyDataset  # noqa: E402
from test_same_hashes import (AFTER_ROUND0, AFTER_ROUND0_CASES, BEFORE, CASES, DATA, fingerprint,  # noqa: E402
                              fingerprint_gap, run_case)


def main(label: str) -> None:
    dataset = ToyDataset(silos=11, per_silo=16, size=32)
    for recording, names in ((BEFORE, sorted(CASES)), (AFTER_ROUND0, AFTER_ROUND0_CASES)):
        path = DATA / recording
        record = json.loads(path.read_text())
        record.setdefault("machines", {})
        record.setdefault("fingerprints", {})
        exact = {}
        for name in names:
            result = run_case(name, recording, dataset, Path(tempfile.mkdtemp()))
            exact[name] = {k: result[k] for k in ("backbone_hashes", "global_hash", "rmse")}
            if name in record["fingerprints"]:
                known = record["fingerprints"][name]
                gap = max(fingerprint_gap(w, known["silos"][s]) for s, w in result["weights"].items())
                print(f"{recording} {name}: {gap:.2e} of the norm from the recorded fingerprint, "
                      f"rmse {result['rmse']:.9f} vs {known['rmse']:.9f}")
            else:
                record["fingerprints"][name] = {"rmse": result["rmse"],
                                                "silos": {s: fingerprint(w) for s, w in result["weights"].items()}}
        same = [m for m, cases in record["machines"].items() if all(cases.get(n) == exact[n] for n in names)]
        if same:
            print(f"{recording}: this CPU reproduces {same[0]!r} bit for bit; nothing added")
        else:
            record["machines"][label] = exact
            print(f"{recording}: added {label!r}")
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
        tmp.replace(path)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
