"""Write, or check, the built-in underlay data files `topologies/data/<name>.json` from GML files.

Run from the repository root when the reference data changes, or to check that the committed
files still match it:

    python -m fedcdl.topologies.tools_build_data REFERENCE_DIR            # write topologies/data/*.json
    python -m fedcdl.topologies.tools_build_data REFERENCE_DIR --check    # compare, write nothing

The GML files are Marfoq et al.'s (github.com/omarfoq/communication-in-cross-silo-fl,
`graph_utils/data/`, Apache-2.0; from the Rocketfuel ISP maps and the Internet Topology Zoo).
Each JSON keeps the silos in GML `id` order with their `label` as name, latitude/longitude
where the GML has them, and the edges in file order with their `distance` in km. The test
suite needs no GML: it pins invariants of the committed files (see `data_digest`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path

from fedcdl.topologies.underlay import NETWORKS, underlay_from_gml

SOURCE_NOTE = ("Marfoq et al., Throughput-Optimal Topology Design for Cross-Silo Federated Learning "
               "(NeurIPS 2020), github.com/omarfoq/communication-in-cross-silo-fl graph_utils/data/{file}, "
               "Apache-2.0")

DATA_DIR = Path(__file__).resolve().parent / "data"


def data_for(reference_dir: str | Path, name: str) -> dict:
    """The JSON document of built-in network ``name`` built from ``<reference_dir>/<name>.gml``."""
    underlay = underlay_from_gml(Path(reference_dir) / f"{name}.gml", name=name)
    data = underlay.to_json()
    data["source"] = SOURCE_NOTE.format(file=f"{name}.gml")
    return data


def data_digest(data: dict) -> str:
    """sha256 of the canonical JSON (sorted keys, no spaces): what the suite pins per network."""
    return hashlib.sha256(json.dumps(data, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def build_data(reference_dir: str | Path, out_dir: str | Path = DATA_DIR) -> list[Path]:
    """Convert `<reference_dir>/<name>.gml` for every built-in network; returns the files written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name in NETWORKS:
        target = out_dir / f"{name}.json"
        fd, temporary = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=out_dir)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as handle:
                handle.write(json.dumps(data_for(reference_dir, name), indent=1) + "\n")
            os.chmod(temporary, 0o644)
            os.replace(temporary, target)
        except BaseException:
            Path(temporary).unlink(missing_ok=True)
            raise
        written.append(target)
    return written


def check_data(reference_dir: str | Path, data_dir: str | Path = DATA_DIR) -> list[str]:
    """Differences between the committed files and what the GML files give; [] when they match."""
    problems = []
    for name in NETWORKS:
        path = Path(data_dir) / f"{name}.json"
        try:
            committed = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            problems.append(f"{path}: cannot read: {err}")
            continue
        wanted = data_for(reference_dir, name)
        if data_digest(committed) != data_digest(wanted):
            keys = sorted(k for k in set(committed) | set(wanted) if committed.get(k) != wanted.get(k))
            problems.append(f"{path}: differs from {Path(reference_dir) / (name + '.gml')} in {keys}")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fedcdl.topologies.tools_build_data", description=__doc__.split("\n")[0])
    parser.add_argument("reference_dir", type=Path, help="folder holding <network>.gml for every built-in network")
    parser.add_argument("--check", action="store_true", help="compare with the committed files, write nothing")
    parser.add_argument("--out", type=Path, default=DATA_DIR, help="where the JSON files are (default: the package's)")
    args = parser.parse_args(argv)
    try:
        if args.check:
            problems = check_data(args.reference_dir, args.out)
            for line in problems:
                print(line, file=sys.stderr)
            if not problems:
                print(f"{len(NETWORKS)} networks in {args.out} match {args.reference_dir}")
            return 1 if problems else 0
        for path in build_data(args.reference_dir, args.out):
            print(path)
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
