"""Regenerate ``flatcloud_pb2.py`` from ``flatcloud.proto`` (needs the ``dev`` extra: grpcio-tools).

    python proto/generate.py

The generated module is committed so that installing flatcloud needs no
protobuf compiler; ``tests/proto/test_schema.py`` fails when it is stale.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def generate(out_dir: Path) -> Path:
    from grpc_tools import protoc

    code = protoc.main(["protoc", f"-I{HERE}", f"--python_out={out_dir}", str(HERE / "flatcloud.proto")])
    if code != 0:
        raise RuntimeError(f"protoc failed with exit code {code}")
    return out_dir / "flatcloud_pb2.py"


if __name__ == "__main__":
    print(generate(HERE))
    sys.exit(0)
