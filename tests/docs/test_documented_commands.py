"""The ``focused-stereo`` command lines of the README and the docs are ones the command accepts.

Each line is parsed by the command's own parser (no run), and a ``train --resume`` line is
checked against the train line before it that writes the same run folder: the resume refuses a
configuration that would train differently, so a copied sequence would stop there.
"""

import re
import shlex
from pathlib import Path

import pytest
from focused_stereo.cli import build_parser
from focused_stereo.training.checkpoint import config_differences
from focused_stereo.training.config import load_config
from focused_stereo.training.train import _RESUME_SECTIONS, _VALIDATION_KEYS

ROOT = Path(__file__).resolve().parents[2]
PAGES = [ROOT / "README.md", ROOT / "examples" / "stereo" / "README.md",
         *sorted((ROOT / "docs").glob("*.rst"))]


def command_lines(page: Path) -> list[list[str]]:
    """The ``focused-stereo`` commands of the page's bash blocks, continuations joined, in order
    (``python -m focused_stereo`` and ``torchrun ... -m focused_stereo`` included)."""
    text = page.read_text()
    if page.suffix == ".md":
        blocks = re.findall(r"```bash\n(.*?)```", text, re.S)
    else:
        blocks = re.findall(r"\.\. code-block:: bash\n((?:\n|   .*\n)+)", text)
    commands = []
    for block in blocks:
        for line in re.sub(r"\\\n", " ", block).splitlines():
            words = shlex.split(line, comments=True)
            for program in ("focused-stereo", "focused_stereo"):
                if program in words:
                    commands.append(words[words.index(program) + 1:])
    return commands


DOCUMENTED = [(page, words) for page in PAGES for words in command_lines(page)]


@pytest.mark.parametrize(("page", "words"), DOCUMENTED,
                         ids=[f"{p.relative_to(ROOT)}:{' '.join(w)[:60]}" for p, w in DOCUMENTED])
def test_documented_command_parses(page, words):
    if "--help" in words:
        with pytest.raises(SystemExit) as exit_info:
            build_parser().parse_args(words)
        assert exit_info.value.code == 0
        return
    args, unknown = build_parser().parse_known_args(words)
    assert not unknown, f"{page.name}: {shlex.join(words)}: unknown {unknown}"


def _run_dir(args) -> Path:
    return Path(args.run_dir) if args.run_dir else Path("runs") / Path(args.config).stem


@pytest.mark.parametrize("page", PAGES, ids=[str(page.relative_to(ROOT)) for page in PAGES])
def test_a_documented_resume_continues_the_run_written_before_it(page):
    trained = {}
    for words in command_lines(page):
        if words[:1] != ["train"]:
            continue
        args = build_parser().parse_args(words)
        cfg = load_config(args.config, overrides=args.set)
        run_dir = _run_dir(args)
        if args.resume and run_dir in trained:
            differences = config_differences(trained[run_dir], cfg, _RESUME_SECTIONS,
                                             ignore=_VALIDATION_KEYS)
            assert not differences, f"{page.name}: {shlex.join(words)}: {differences}"
        trained[run_dir] = cfg


def test_the_reader_finds_the_readme_commands():
    # A reader that found no line would pass the tests above.
    commands = command_lines(ROOT / "README.md")
    assert ["demo", "--quick"] in commands
    assert any(words[:1] == ["train"] and "--resume" in words for words in commands)
