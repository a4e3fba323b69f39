"""Fill in deploy/cluster.yaml for your machines: the launcher config `ray up` takes.

    python deploy/fill_cluster.py deploy/cluster.yaml my-site.yaml \\
        --fill REPO_URL=https://github.com/you/poaql-dist.git --fill REV=$(git rev-parse HEAD) \\
        -o deploy/my-cluster.yaml

my-site.yaml is an override file: the keys it sets replace those of cluster.yaml (mappings are
merged key by key, anything else, lists included, is replaced whole), e.g.

    provider:
      head_ip: 10.0.0.10
      worker_ips: [10.0.0.11, 10.0.0.12]
    auth:
      ssh_user: ray
      ssh_private_key: ~/.ssh/id_ed25519

`--fill NAME=VALUE` replaces the placeholder <NAME> wherever it is left in a string (the package's
REPO_URL and REV inside the setup commands). The result must have no placeholder left, and it
goes through Ray's own schema validation before it is written (tests/test_cluster.py runs this
script, then `ray up` on its output).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Any

import yaml

PLACEHOLDER = re.compile(r"<([A-Z][A-Z0-9_]*)>")


def merged(base: Any, override: Any) -> Any:
    """`override` over `base`: mappings merge key by key; any other value replaces."""
    if isinstance(base, dict) and isinstance(override, dict):
        out = dict(base)
        for key, value in override.items():
            out[key] = merged(base[key], value) if key in base else value
        return out
    return override


def filled(value: Any, fills: dict[str, str]) -> Any:
    if isinstance(value, str):
        return PLACEHOLDER.sub(lambda m: fills.get(m.group(1), m.group(0)), value)
    if isinstance(value, dict):
        return {key: filled(item, fills) for key, item in value.items()}
    if isinstance(value, list):
        return [filled(item, fills) for item in value]
    return value


def placeholders_left(value: Any, where: str = "") -> list[str]:
    """`key.path: <NAME>` for every placeholder still in the config."""
    if isinstance(value, str):
        return [f"{where}: <{name}>" for name in PLACEHOLDER.findall(value)]
    if isinstance(value, dict):
        items: list[tuple[str, Any]] = [(f"{where}.{k}".lstrip("."), v) for k, v in value.items()]
    elif isinstance(value, list):
        items = [(f"{where}[{i}]", v) for i, v in enumerate(value)]
    else:
        return []
    return [left for key, item in items for left in placeholders_left(item, key)]


def validate(config: dict[str, Any]) -> None:
    """Ray's own check of a launcher config (ray-schema.json after the provider's defaults)."""
    from ray.autoscaler._private.util import prepare_config, validate_config

    validate_config(prepare_config(config))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("base", type=Path, help="the shipped config, deploy/cluster.yaml")
    parser.add_argument("override", type=Path, help="your override file (YAML)")
    parser.add_argument("--fill", action="append", default=[], metavar="NAME=VALUE")
    parser.add_argument("-o", "--output", type=Path, help="where to write it (default: stdout)")
    args = parser.parse_args(argv)

    fills = {}
    for item in args.fill:
        name, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--fill {item!r}: expected NAME=VALUE")
        fills[name.strip("<>")] = value
    override = yaml.safe_load(args.override.read_text()) or {}  # an empty file changes nothing
    if not isinstance(override, dict):
        parser.error(f"{args.override}: expected a mapping of keys to override")
    config = merged(yaml.safe_load(args.base.read_text()), override)
    config = filled(config, fills)
    left = placeholders_left(config)
    if left:
        print("fill_cluster.py: error: placeholders left:\n  " + "\n  ".join(left), file=sys.stderr)
        return 2
    try:
        validate(config)
    except Exception as exc:  # jsonschema's ValidationError, or Ray's ValueError
        print(f"fill_cluster.py: error: Ray rejects the config: {exc}", file=sys.stderr)
        return 2
    text = f"# Written by deploy/fill_cluster.py from {args.base} and {args.override}.\n"
    text += yaml.safe_dump(config, sort_keys=False, width=100)
    if args.output:
        args.output.write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
