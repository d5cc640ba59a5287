"""Every docstring example is on a page of the API reference, so the doctest build runs it.

The examples run only where autodoc pulls their docstring into a page (``.ci/run``'s
``sphinx-build -b doctest``); an example in a module that no page documents is shown by nothing
and checked by nothing, however wrong it becomes.
"""

import importlib
import inspect
import pkgutil
import re
from pathlib import Path

import focused_stereo

import focused_loss

API = Path(__file__).resolve().parents[2] / "docs" / "api"
_DIRECTIVE = re.compile(r"^\.\. (automodule|autoclass|autofunction):: (\S+)((?:\n   .*)*)", re.M)


def _resolve(dotted: str):
    module, _, name = dotted.rpartition(".")
    try:
        return importlib.import_module(dotted)
    except ModuleNotFoundError:
        return getattr(importlib.import_module(module), name)


def _option(body: str, name: str) -> list[str] | None:
    match = re.search(rf":{name}:(.*)", body)
    if match is None:
        return None
    return [item.strip() for item in match.group(1).split(",") if item.strip()]


def documented() -> tuple[set[int], set[int]]:
    """The ids of the objects the API pages document, and of the classes documented with their
    members."""
    objects: set[int] = set()
    with_members: set[int] = set()
    for page in API.glob("*.rst"):
        for kind, dotted, body in _DIRECTIVE.findall(page.read_text()):
            target = _resolve(dotted)
            members = _option(body, "members")
            if kind != "automodule":
                objects.add(id(target))
                if members is not None:
                    with_members.add(id(target))
                continue
            if members is None:
                continue
            names = members or getattr(target, "__all__", None) or [
                name for name, obj in vars(target).items() if not name.startswith("_")
                and getattr(obj, "__module__", None) == target.__name__]
            names = [name for name in names if name not in (_option(body, "exclude-members") or [])]
            for name in names:
                obj = getattr(target, name)
                objects.add(id(obj))
                if inspect.isclass(obj):
                    with_members.add(id(obj))  # automodule's :members: reaches into its classes
    return objects, with_members


def examples() -> list[tuple[str, object, type | None]]:
    """(qualified name, object, its class for a method) of every docstring with an example."""
    found = []
    for package in (focused_loss, focused_stereo):
        modules = [package] + [
            importlib.import_module(info.name)
            for info in pkgutil.walk_packages(package.__path__, package.__name__ + ".")
            if not info.name.endswith("__main__")]  # __main__ runs the command line
        for module in modules:
            for name, obj in vars(module).items():
                if getattr(obj, "__module__", None) != module.__name__ or name.startswith("_"):
                    continue
                if ">>>" in (obj.__doc__ or ""):
                    found.append((f"{module.__name__}.{name}", obj, None))
                if inspect.isclass(obj):
                    for attr, member in vars(obj).items():
                        member = getattr(member, "__func__", getattr(member, "fget", member))
                        if (inspect.isfunction(member) and not attr.startswith("_")
                                and ">>>" in (member.__doc__ or "")):
                            found.append((f"{module.__name__}.{name}.{attr}", member, obj))
    return found


def test_every_docstring_example_is_on_an_api_page():
    objects, with_members = documented()
    missing = [name for name, obj, owner in examples()
               if (id(owner) not in with_members if owner else id(obj) not in objects)]
    assert not missing, f"examples that no page of docs/api/ documents (so never run): {missing}"


def expected_output(example: str) -> list[str]:
    """The lines of a doctest example that are output to compare, not code."""
    return [line for line in (line.strip() for line in example.splitlines())
            if line and not line.startswith((">>>", "..."))]


def test_every_docstring_example_shows_output_to_compare():
    # An example that prints nothing fails only if it raises: a wrong value passes.
    silent = []
    for name, obj, _ in examples():
        body = inspect.getdoc(obj).split(">>>", 1)[1]
        if not expected_output(">>>" + body.split("\n\n", 1)[0]):
            silent.append(name)
    assert not silent, f"examples without output to compare: {silent}"


def test_the_reader_finds_the_examples_and_the_pages():
    # A reader that found nothing on either side would pass the test above.
    objects, _ = documented()
    names = {name for name, _, _ in examples()}
    assert {"focused_loss.losses.FocusedL1", "focused_stereo.models.dispfullnet.DispFullNet",
            "focused_loss.metrics.confidence.roc_curve"} <= names
    assert id(focused_loss.FocusedL1) in objects
    assert id(focused_loss.metrics.roc_curve) in objects
