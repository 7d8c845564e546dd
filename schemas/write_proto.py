"""Regenerate ``schemas/proto/*.proto`` from the dataclasses: ``python -m schemas.write_proto``."""

from __future__ import annotations

from pathlib import Path

from pipeline import codec
from schemas import ALL_SCHEMAS


def main() -> None:
    folder = Path(__file__).resolve().parent / "proto"
    folder.mkdir(exist_ok=True)
    for cls in ALL_SCHEMAS:
        if cls.PROTO_NAME.startswith("pipeline."):
            path = folder / (cls.PROTO_NAME.split(".")[1] + ".proto")
            path.write_text(codec.proto_text(cls))
            print(path)


if __name__ == "__main__":
    main()
