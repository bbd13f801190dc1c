"""Docs that quote a number are checked against the code that holds it.

The limits tables in README.md and proto/README.md name, per row, the constants
(``proto/limits.py`` unless a backticked ``path.py`` comes first) whose values
the row's value cell gives, in order.  A value is a small expression: numbers
with an optional unit (B, KiB, MiB, s), superscript powers, ``·``, ``+`` and
``/``; a row whose constant is a function, ``max_frame_bytes(atlas)``, writes the
formula in its argument's name and is checked at several sizes.
"""

from __future__ import annotations

import importlib
import inspect
import re
from pathlib import Path

import pytest

from flatcloud.proto import limits
from helpers import ROOT

UNITS = {"B": 1, "KiB": 1 << 10, "MiB": 1 << 20, "s": 1}
SUPERSCRIPT = str.maketrans("⁰¹²³⁴⁵⁶⁷⁸⁹", "0123456789")


def table(path: Path, heading: str) -> list[dict[str, str]]:
    """Rows of the first Markdown table under ``heading``, as {column: cell}."""
    lines = path.read_text().splitlines()
    start = lines.index(heading)
    rows = []
    for line in lines[start + 1:]:
        if line.startswith("#"):
            break
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif rows:
            break
    header, _, *body = rows
    assert body, f"no table under {heading!r} in {path}"
    return [dict(zip(header, r, strict=True)) for r in body]


def constants(cell: str) -> list[tuple[str, object]]:
    """(name as written, value) of each backticked constant; ``name(arg)`` gives the function."""
    module, found = limits, []
    for name in re.findall(r"`([^`]+)`", cell):
        if name.endswith(".py"):
            module = importlib.import_module("flatcloud." + name[:-3].replace("/", "."))
            continue
        found.append((name, getattr(module, name.split("(")[0])))
    return found


def quantities(cell: str, variables: tuple[str, ...]) -> list[str]:
    """The value cell's expressions, as Python."""
    number = r"-?\d+(?:\.\d+)?"
    term = rf"(?:{'|'.join(map(re.escape, variables)) + '|' if variables else ''}{number})[⁰¹²³⁴⁵⁶⁷⁸⁹]*(?:\s?(?:KiB|MiB|B|s)\b)?"
    out = []
    for found in re.finditer(rf"{term}(?:\s*[·+/]\s*{term})*", cell):
        text = found.group(0)
        if not re.search(r"\d", text):
            continue
        expr = re.sub(r"[⁰¹²³⁴⁵⁶⁷⁸⁹]+", lambda s: "**" + s.group(0).translate(SUPERSCRIPT), text)
        expr = re.sub(r"\s?\b(KiB|MiB|B|s)\b", lambda u: f"*{UNITS[u.group(1)]}", expr)
        out.append(expr.replace("·", "*").replace("/", "//"))
    return out


def check(rows: list[dict[str, str]]) -> set[str]:
    named = set()
    for row in rows:
        consts = constants(row["constant"])
        assert consts, f"row {row['limit']!r} names no constant"
        variables = tuple(n.split("(")[1].rstrip(")") for n, v in consts if callable(v))
        exprs = quantities(row["value"], variables)
        assert len(exprs) == len(consts), f"row {row['limit']!r}: values {exprs} for constants {[n for n, _ in consts]}"
        for (name, value), expr in zip(consts, exprs):
            named.add(name.split("(")[0])
            if callable(value):
                (var,) = inspect.signature(value).parameters
                for size in (0, 1, 127, 128, 4096 * 3, 12345678, limits.MAX_ATLAS_BYTES):
                    doc = eval(expr.replace(variables[0], str(size)))            # noqa: S307 (our own README)
                    assert doc == value(size), f"row {row['limit']!r}: {row['value']} at {size} is {doc}, {name} says {value(size)}"
            else:
                assert eval(expr) == value, f"row {row['limit']!r}: {row['value']!r} gives {eval(expr)}, {name} = {value}"  # noqa: S307
    return named


def test_readme_limits_table_is_the_code():
    named = check(table(ROOT / "docs" / "operations.md", "### Limits"))
    own = {n for n, v in vars(limits).items() if n.isupper()}
    derived = {"MAX_FRAME_BYTES", "FRAME_OVERHEAD_BYTES"}             # max_frame_bytes's row gives both
    assert own - derived <= named, f"limits not in docs/operations.md's table: {sorted(own - derived - named)}"


def test_protocol_readme_limits_table_is_the_code():
    check(table(ROOT / "proto" / "README.md", "## Limits"))


@pytest.mark.parametrize("cell, expected", [("2·512³ B + 64 MiB", ["2*512**3*1 + 64*1048576"]), ("-7..22", ["-7", "22"]),
                                            ("ping every 10 s, drop after 20 s", ["10*1", "20*1"]), ("1000 Hz", ["1000"])])
def test_value_parser(cell, expected):
    assert quantities(cell, ()) == expected


def test_a_wrong_number_fails():
    with pytest.raises(AssertionError, match="MAX_CLIENT_FRAME_BYTES = 8192"):
        check([{"limit": "frame from a viewer", "value": "4 KiB", "constant": "`MAX_CLIENT_FRAME_BYTES`"}])
    with pytest.raises(AssertionError, match=r"max_frame_bytes\(atlas\) says"):
        check([{"limit": "frame", "value": "atlas + atlas/128 + 4 KiB", "constant": "`max_frame_bytes(atlas)`"}])


def test_the_protocol_readme_states_the_default_light_the_code_has():
    from flatcloud.proto import messages

    text = (ROOT / "proto" / "README.md").read_text()
    direction = ", ".join(f"{v:g}" for v in messages.DEFAULT_LIGHT_DIRECTION)
    assert (f"is the direction ({direction}) made unit length, albedo {messages.DEFAULT_ALBEDO:g} and\nextinction {messages.DEFAULT_EXTINCTION:.1f}"
            in text)


@pytest.mark.parametrize("doc", ["README.md", "proto/README.md", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md"))])
def test_every_relative_link_of_the_docs_resolves(doc):
    """The README is the front door and docs/ holds the rest: a page or image a link names must exist beside it."""
    path = ROOT / doc
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", path.read_text()) + re.findall(r'src="([^"]+)"', path.read_text())
    missing = [t for t in targets if not t.startswith(("http://", "https://", "mailto:")) and not (path.parent / t).exists()]
    assert not missing, f"{doc} links to what is not there: {missing}"


#: a repository path as the docs and docstrings name one: ``server/serve/core.py``, ``kernels/glsl/raymarch.glsl``, ...
REPO_PATH = re.compile(r"(?<![\w./-])((?:server|client|proto|kernels|flatcloud|tests|docker|docs)/[\w./-]+?"
                       r"\.(?:py|cl|h|glsl|json|js|mjs|md|toml|conf|yaml|png|html))(?![\w.])")
SOURCES = ["README.md", "proto/README.md", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md")),
           *sorted(str(p.relative_to(ROOT)) for folder in ("server", "client", "proto", "flatcloud", "tests")
                   for p in (ROOT / folder).rglob("*.py") if "node_modules" not in p.parts and "__pycache__" not in p.parts
                   and p.name != "test_docs.py")]       # this file names a moved path on purpose (below)


@pytest.mark.parametrize("source", SOURCES)
def test_every_repository_path_a_doc_or_docstring_names_exists(source):
    """After a file moves, no page or docstring still sends a reader to where it was."""
    named = set(REPO_PATH.findall((ROOT / source).read_text()))
    wheel = ("flatcloud/client/", "flatcloud/kernels/", "flatcloud/proto/", "flatcloud/server/")   # installed packages' paths
    missing = sorted(p for p in named if not (ROOT / p).exists() and "*" not in p and not p.startswith(wheel))
    assert not missing, f"{source} names what is not there: {missing}"


def test_a_moved_path_is_caught():
    assert REPO_PATH.findall("see server/relay.py and `proto/vectors/frames.json`.") == ["server/relay.py", "proto/vectors/frames.json"]
    assert not (ROOT / "server/relay.py").exists()
