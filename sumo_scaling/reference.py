"""The settings and command reference (``docs/reference.md``), generated from the definitions:
``python -m sumo_scaling.reference docs/reference.md`` rewrites it, and a test fails when it is
stale."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .options import Option, shown_value

HEADER = """# Reference

Generated from the code by `python -m sumo_scaling.reference docs/reference.md`; do not edit.

Every setting is one field of a config dataclass. It is a key of a scenario file (in the section
named above its table) and, where a flag is listed, a command-line flag of the commands that use
it; both take the same values, checked by the same rules. Lists are written `[a, b]` in a
scenario and `a,b` or `a b` on the command line; `inf` is a number; paths in a scenario are
relative to it. `sumo-scaling calibrate ... --save-config FILE` (and `simulate`) writes the
settings a command line gave as a scenario file that `sumo-scaling run FILE` runs again.
"""

_KIND = {
    "int": "whole number",
    "float": "number",
    "optional float": "number or none",
    "floats": "numbers",
    "ints": "whole numbers",
    "words": "names",
    "pairs": "table",
    "bool": "true/false",
    "str": "text",
}


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _row(o: Option) -> str:
    spec = o.spec
    flag = f"`{o.flag}`" if o.flag else "(scenario only)"
    if spec.negative:
        flag += f", `--{spec.negative}`"
    kind = ("files" if o.kind == "words" else "file") if spec.path else _KIND[o.kind]
    default = shown_value(o.default, o.kind).replace("%%", "%")
    default = f"`{default.lower() if o.kind == 'bool' else default}`" if default else ""
    allowed = spec.bounds_text()
    return (
        f"| `{o.scenario_key[1]}` | {flag} | {kind} | {default} | {spec.unit} | "
        f"{_cell(allowed)} | {_cell(spec.help)} |"
    )


def settings_markdown() -> str:
    from .scenario import OPTIONS

    out = []
    for section in dict.fromkeys(o.scenario_key[0] for o in OPTIONS):
        out += [
            f"### [{section}]",
            "",
            "| key | flag | type | default | unit | allowed | what |",
            "|---|---|---|---|---|---|---|",
        ]
        out += [_row(o) for o in OPTIONS if o.scenario_key[0] == section]
        out.append("")
    return "\n".join(out)


def _leaves(parser: argparse.ArgumentParser, name: str):
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield name, parser
        return
    for sub_name, sub in subs[0].choices.items():
        yield from _leaves(sub, f"{name} {sub_name}".strip())


def commands_markdown() -> str:
    from .cli import build_parser

    columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"  # the help's line width, so that the page does not vary
    try:
        out = []
        for name, parser in _leaves(build_parser(), ""):
            out += [
                f"### sumo-scaling {name}",
                "",
                "```text",
                parser.format_help().rstrip(),
                "```",
                "",
            ]
        return "\n".join(out)
    finally:
        if columns is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = columns


def reference_markdown() -> str:
    return (
        "\n".join(
            [HEADER, "## Settings", "", settings_markdown(), "## Commands", "", commands_markdown()]
        ).rstrip()
        + "\n"
    )


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    text = reference_markdown()
    if not args:
        sys.stdout.write(text)
    else:
        from .core.files import write_text_atomic

        write_text_atomic(Path(args[0]), text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
