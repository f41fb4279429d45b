"""Write the JSON Schema of every wire message to ``schemas/json/<Model>.schema.json``.

Run ``python -m schemas.generate`` after changing a model; ``--check`` exits 1 (listing the files)
when the checked-in files differ from the models, which the test suite relies on.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from schemas import WIRE_MODELS

JSON_DIR = Path(__file__).with_name("json")


def closed_pattern_keys(node):
    """``additionalProperties: false`` beside every ``patternProperties`` of ``schema``, in place: a
    dict with constrained keys (``probabilities``, ``evidence``) refuses any other key in pydantic,
    while JSON Schema lets a key that matches no pattern through with any value unless told not to."""
    if isinstance(node, dict):
        if "patternProperties" in node:
            node.setdefault("additionalProperties", False)
        for value in node.values():
            closed_pattern_keys(value)
    elif isinstance(node, list):
        for value in node:
            closed_pattern_keys(value)
    return node


def render(model: type) -> str:
    schema = closed_pattern_keys(model.model_json_schema())
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["$id"] = f"rollmap/{model.__name__}.schema.json"
    return json.dumps(schema, indent=2, sort_keys=True) + "\n"


def expected_files() -> dict[str, str]:
    return {f"{model.__name__}.schema.json": render(model) for model in WIRE_MODELS}


def stale_files(directory: Path = JSON_DIR) -> list[str]:
    """Names of schema files that are missing, different from the models, or left over."""
    expected = expected_files()
    stale = [name for name, text in expected.items()
             if not (directory / name).is_file() or (directory / name).read_text() != text]
    stale += sorted(p.name for p in directory.glob("*.schema.json") if p.name not in expected)
    return stale


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m schemas.generate", description=__doc__)
    parser.add_argument("--check", action="store_true", help="only compare, write nothing")
    args = parser.parse_args(argv)
    if args.check:
        stale = stale_files()
        for name in stale:
            print(f"out of date: schemas/json/{name}")
        return 1 if stale else 0
    JSON_DIR.mkdir(exist_ok=True)
    expected = expected_files()
    for leftover in JSON_DIR.glob("*.schema.json"):
        if leftover.name not in expected:
            leftover.unlink()
    for name, text in expected.items():
        (JSON_DIR / name).write_text(text)
    print(f"wrote {len(expected)} schema files to schemas/json/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
