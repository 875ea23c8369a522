"""Digest of every export of a finished ``align`` output folder, to check that a change keeps them byte for byte.

    python scripts/output_manifest.py OUT > manifest.json
    python scripts/output_manifest.py OUT --against manifest.json   # exit 1 and list what differs

Every file of :data:`morphoalign.collection.export.OUTPUT_FILES` and :data:`OUTPUT_FOLDERS` is hashed as
written, except ``pairs.csv``, whose ``seconds`` column (measured time) is left out, and the results store,
whose pairs carry the same measured seconds.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import sys
from pathlib import Path

from morphoalign.collection.export import OUTPUT_FILES, OUTPUT_FOLDERS

#: Columns that hold measured time, not results.
TIMED_COLUMNS = {"seconds"}


def _pairs_without_time(path: Path) -> bytes:
    rows = list(csv.reader(io.StringIO(path.read_text(encoding="utf-8"))))
    keep = [i for i, name in enumerate(rows[0]) if name not in TIMED_COLUMNS]
    return "\n".join(",".join(row[i] for i in keep) for row in rows).encode()


def manifest(out: Path) -> dict[str, str]:
    """``{relative path: sha256}`` of the exports in ``out``."""
    digests = {}
    names = [name for group in OUTPUT_FILES.values() for name in group]
    for name in names:
        path = out / name
        if path.is_file():
            data = _pairs_without_time(path) if name == "pairs.csv" else path.read_bytes()
            digests[name] = hashlib.sha256(data).hexdigest()
    for folder, suffix in OUTPUT_FOLDERS.values():
        for path in sorted((out / folder).glob(f"*{suffix}")):
            digests[f"{folder}/{path.name}"] = hashlib.sha256(path.read_bytes()).hexdigest()
    return digests


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--against", type=Path, default=None, help="A manifest to compare with.")
    args = parser.parse_args(argv)
    found = manifest(args.out)
    if args.against is None:
        json.dump(found, sys.stdout, indent=1, sort_keys=True)
        sys.stdout.write("\n")
        return 0
    expected = json.loads(args.against.read_text())
    differ = sorted(k for k in set(found) | set(expected) if found.get(k) != expected.get(k))
    for name in differ:
        print(f"differs: {name}")
    print(f"{len(found) - len(differ)} of {len(set(found) | set(expected))} files identical")
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main())
