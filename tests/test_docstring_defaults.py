"""Every default a public docstring states is the default the signature has.

A default written into a docstring drifts when the code's default changes; this reads the
statements of the form "default ``value``" in an Args entry, and "default(s) ... ``name=value``"
anywhere, and compares each literal value with the signature.
"""

import ast
import inspect
import re

import pytest

import focused_loss
from focused_loss import functional, metrics, priors, variance

_SECTIONS = ("Args:", "Shape:", "Returns:", "Raises:", "Example:", "Examples:", "Attributes:",
             "Call:", "Note:")
_ENTRY = re.compile(r"^(\s+)(\w+(?:, \w+)*): ?(.*)$")
_ENTRY_DEFAULT = re.compile(r"\bdefault:?\s+``([^`]+)``")
# "default" or "defaults", then up to the end of its clause, where ``...`` spans count whole.
_DEFAULTS_CLAUSE = re.compile(r"\b[Dd]efaults?\b((?:``[^`]*``|[^.;)`])*)")
_NAMED_VALUE = re.compile(r"``(\w+)=([^`]+)``")
_MISSING = object()


def public_callables():
    found = {}
    for module in (focused_loss, functional, priors, variance, metrics):
        for name in module.__all__:
            obj = getattr(module, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return sorted(found.items())


def literal(text: str):
    try:
        return ast.literal_eval(text.strip())
    except (ValueError, SyntaxError):
        return _MISSING  # not a literal (e.g. an object's repr): nothing to compare


def arg_entries(doc: str) -> dict[str, str]:
    """The text of each Args entry (continuation lines joined), by parameter name."""
    entries: dict[str, str] = {}
    lines = doc.splitlines()
    if "Args:" not in [line.strip() for line in lines]:
        return entries
    start = [line.strip() for line in lines].index("Args:") + 1
    current: list[str] | None = None
    indent = None
    for line in lines[start:]:
        if line.strip() in _SECTIONS:
            break
        match = _ENTRY.match(line)
        if match and (indent is None or len(match.group(1)) == indent):
            indent = len(match.group(1))
            current = [match.group(3)]
            for name in match.group(2).split(", "):
                entries[name] = current  # type: ignore[assignment]
        elif current is not None:
            current.append(line.strip())
    return {name: " ".join(parts) for name, parts in entries.items()}


def stated_defaults(doc: str) -> list[tuple[str, str]]:
    """(parameter, literal text) for every default the docstring states."""
    stated = []
    for name, text in arg_entries(doc).items():
        stated += [(name, value) for value in _ENTRY_DEFAULT.findall(text)]
    flat = " ".join(doc.split())
    for clause in _DEFAULTS_CLAUSE.findall(flat):
        stated += _NAMED_VALUE.findall(clause)
    return stated


@pytest.mark.parametrize(("qualname", "obj"), public_callables(),
                         ids=[qualname for qualname, _ in public_callables()])
def test_stated_defaults_match_the_signature(qualname, obj):
    doc = inspect.getdoc(obj) or ""
    parameters = inspect.signature(obj).parameters
    for name, text in stated_defaults(doc):
        value = literal(text)
        if name not in parameters or value is _MISSING:
            continue
        default = parameters[name].default
        assert default is not inspect.Parameter.empty, f"{qualname}: {name} has no default"
        same_kind = type(value) is type(default) or {type(value), type(default)} == {int, float}
        assert value == default and same_kind, (
            f"{qualname}: the docstring says {name} defaults to {text}, the signature to "
            f"{default!r}")


def test_the_library_states_defaults_that_this_reads():
    # A reader that silently found nothing would pass every check above.
    stated = {qualname: dict(stated_defaults(inspect.getdoc(obj) or ""))
              for qualname, obj in public_callables()}
    assert stated["focused_loss.losses.FocusedL1"]["logit_penalty"] == "0.003"
    assert stated["focused_loss.functional.focused_l1_loss"]["validate_args"] == "True"


def test_the_reader_finds_both_forms_of_statement():
    doc = """Summary. The default ``alpha=0.5`` is mild (the defaults) and ``alpha=9`` is not.

    Args:
        alpha: a weight; default
            ``0.5``.
        beta, gamma: flags; default ``True``.

    Shape:
        default ``7`` here is not an Args entry.
    """
    assert sorted(stated_defaults(inspect.cleandoc(doc))) == [
        ("alpha", "0.5"), ("alpha", "0.5"), ("beta", "True"), ("gamma", "True")]
