"""Generate the Python wire code in src/d2sr/v1 from proto/d2sr/v1/*.proto.

The .proto files are the single source of truth; the generated modules are checked in so
that `pip install` needs no protoc, and tests/test_proto.py fails when they are stale.

    python tools/gen_proto.py            # regenerate in place
    python tools/gen_proto.py --out DIR  # generate under DIR (the staleness test uses this)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from grpc_tools import protoc

ROOT = Path(__file__).resolve().parent.parent
PROTO_ROOT = ROOT / "proto"


def proto_files() -> list[Path]:
    return sorted((PROTO_ROOT / "d2sr" / "v1").glob("*.proto"))


def generate(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    args = [
        "protoc",
        f"-I{PROTO_ROOT}",
        f"--python_out={out}",
        f"--pyi_out={out}",
        *(str(p.relative_to(PROTO_ROOT)) for p in proto_files()),
    ]
    if protoc.main(args) != 0:
        raise SystemExit("protoc failed on " + " ".join(args[1:]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "src")
    generate(parser.parse_args().out)


if __name__ == "__main__":
    sys.exit(main())
