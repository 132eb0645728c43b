"""docs/api.md against the code: every public name of ``cloudmatrix`` is documented, with the
parameters it really takes, and nothing documented is gone from the code.

Public: the names in ``cloudmatrix.__all__``; for an exported module, its own functions, classes
and UPPER_CASE constants; for an exported class, its public methods and properties. In
docs/api.md a signature is a line that starts with ``cm.NAME(`` (a usage example such as
``res = cm.first_pass(mb, [sun])`` does not start the line, so it is not one); any other
mention of ``cm.NAME`` documents an attribute or constant.

Catches: a new public function, parameter or preset left out of the page; a parameter renamed,
reordered, given or stripped of a default or made keyword-only without the page following; a
page that still lists a function the code has dropped.
"""

from __future__ import annotations

import ast
import inspect
import re
import types
from pathlib import Path

import pytest

import cloudmatrix as cm

API_MD = Path(__file__).resolve().parents[2] / "docs" / "api.md"

_SIGNATURE = re.compile(r"^(cm(?:\.\w+)+)\(", re.M)
_MENTION = re.compile(r"(?<![\w.])(cm(?:\.\w+)+)(?![\w(])")
_NO_DEFAULT = object()
_ANY_DEFAULT = object()  # a default that is not a literal (a factory, an object)


def _own(module: types.ModuleType, value) -> bool:
    return getattr(value, "__module__", None) == module.__name__


def public_api() -> dict[str, object]:
    """{'cm.qualified.name': object} of everything the page must document."""
    out = {}
    for name in cm.__all__:
        obj = getattr(cm, name)
        if isinstance(obj, types.ModuleType):
            for key, value in vars(obj).items():
                if key.startswith("_"):
                    continue
                if (inspect.isfunction(value) or inspect.isclass(value)) and _own(obj, value):
                    out[f"cm.{name}.{key}"] = value
                    if inspect.isclass(value):
                        out.update(_members(f"cm.{name}.{key}", value))
                elif key.isupper() and not isinstance(value, types.ModuleType):
                    out[f"cm.{name}.{key}"] = value
        else:
            out[f"cm.{name}"] = obj
            if inspect.isclass(obj):
                out.update(_members(f"cm.{name}", obj))
    return out


def _members(qual: str, cls: type) -> dict[str, object]:
    """Public methods and properties a class defines or inherits from the package's classes."""
    out = {}
    for base in cls.__mro__:
        if not base.__module__.startswith("cloudmatrix"):
            continue
        for key, value in vars(base).items():
            if key.startswith("_") or f"{qual}.{key}" in out:
                continue
            if inspect.isfunction(value) or isinstance(value, property):
                out[f"{qual}.{key}"] = value
    return out


def _literal(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return _ANY_DEFAULT


def code_parameters(obj) -> list[tuple[str, bool, object]]:
    """(name, keyword-only, default) of each parameter, without ``self``."""
    params = list(inspect.signature(obj).parameters.values())
    if inspect.isfunction(obj) and params and params[0].name == "self":
        params = params[1:]
    out = []
    for p in params:
        if p.default is inspect.Parameter.empty:
            default = _NO_DEFAULT
        else:
            default = p.default if _literal(repr(p.default)) is not _ANY_DEFAULT else _ANY_DEFAULT
        out.append((p.name, p.kind is inspect.Parameter.KEYWORD_ONLY, default))
    return out


def _split_top_level(text: str) -> list[str]:
    items, depth, cur = [], 0, []
    for ch in text:
        if ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth -= 1
        if ch == "," and depth == 0:
            items.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    items.append("".join(cur))
    return [i.strip() for i in items if i.strip()]


def doc_parameters(text: str, start: int) -> list[tuple[str, bool, object]]:
    """Parameters of the signature whose opening parenthesis is at ``text[start]``; comments
    (``#`` to the end of a line) inside it are ignored."""
    depth, i = 0, start
    while True:
        ch = text[i]
        if ch == "#":
            i = text.index("\n", i)
            continue
        depth += ch in "([{"
        depth -= ch in ")]}"
        if depth == 0:
            break
        i += 1
    body = "\n".join(line.split("#")[0] for line in text[start + 1:i].splitlines())
    out, kw_only = [], False
    for item in _split_top_level(body):
        if item in ("*", "/"):
            kw_only = kw_only or item == "*"
            continue
        name, eq, default = item.partition("=")
        name = name.split(":")[0].strip().lstrip("*")
        out.append((name, kw_only, _literal(default.strip()) if eq else _NO_DEFAULT))
    return out


def documented() -> tuple[str, dict[str, list], set[str]]:
    text = API_MD.read_text()
    signatures = {}
    for m in _SIGNATURE.finditer(text):
        signatures.setdefault(m.group(1), []).append(doc_parameters(text, m.end() - 1))
    return text, signatures, set(_MENTION.findall(text))


def _same(doc, code) -> bool:
    if [(n, k) for n, k, _ in doc] != [(n, k) for n, k, _ in code]:
        return False
    for (_, _, d), (_, _, c) in zip(doc, code, strict=True):
        if (d is _NO_DEFAULT) != (c is _NO_DEFAULT):
            return False
        if _ANY_DEFAULT not in (d, c) and d is not _NO_DEFAULT and d != c:
            return False
    return True


def _render(params) -> str:
    return ", ".join(n + ("" if d is _NO_DEFAULT else "=" + ("..." if d is _ANY_DEFAULT else repr(d)))
                     + (" (keyword-only)" if k else "") for n, k, d in params)


def test_every_public_name_is_documented_with_its_parameters():
    _, signatures, mentions = documented()
    problems = []
    for qual, obj in public_api().items():
        if callable(obj) and not isinstance(obj, property):
            code = code_parameters(obj)
            docs = signatures.get(qual)
            if not docs:
                problems.append(f"{qual}({_render(code)}): no signature line in docs/api.md")
            elif not any(_same(d, code) for d in docs):
                problems.append(f"{qual}: docs/api.md has ({'; '.join(_render(d) for d in docs)}),"
                                f" the code ({_render(code)})")
        elif qual not in mentions and qual not in signatures:
            problems.append(f"{qual}: not mentioned in docs/api.md")
    assert not problems, "\n".join(problems)


def _resolve(qual: str):
    obj = cm
    for part in qual.split(".")[1:]:
        obj = getattr(obj, part)
    return obj


def test_nothing_documented_is_gone_from_the_code():
    _, signatures, mentions = documented()
    public = public_api()
    gone = []
    for qual in sorted(set(signatures) | mentions):
        try:
            _resolve(qual)
        except AttributeError:
            gone.append(qual)
            continue
        if qual in signatures and qual not in public:
            gone.append(f"{qual} (documented as public, but not exported)")
    assert not gone, "docs/api.md names what the code does not have: " + ", ".join(gone)


@pytest.mark.parametrize("doc, code, same", [
    ("(a, b=1, *, c=None)", [("a", False, _NO_DEFAULT), ("b", False, 1), ("c", True, None)], True),
    ("(a, b=2, *, c=None)", [("a", False, _NO_DEFAULT), ("b", False, 1), ("c", True, None)], False),
    ("(a, *, b=1, c=None)", [("a", False, _NO_DEFAULT), ("b", False, 1), ("c", True, None)], False),
    ("(a, c=None)", [("a", False, _NO_DEFAULT), ("b", False, 1), ("c", False, None)], False),
    ("(a,   # (N, 3) float, world\n b=(0, 0, 1))", [("a", False, _NO_DEFAULT),
                                                    ("b", False, (0.0, 0.0, 1.0))], True),
])
def test_signature_comparison(doc, code, same):
    """The checker itself: a changed default, a moved ``*`` or a missing parameter is a
    difference; comments inside the parentheses and 0 against 0.0 are not."""
    assert _same(doc_parameters(doc, 0), code) is same
