"""Every command README.md (and docs/*.md) shows in a shell code block still parses: each ``pointdifformer ...``
names a subcommand whose parser has every flag it uses, each ``make ...`` a target of the Makefile.

Read from whatever README.md holds now (it is rewritten often): shell blocks only (no tag, bash, sh,
shell, console), line continuations joined, comments and ``$ `` prompts dropped, pipelines and ``&&``
lists split into their commands. Values are not checked (README may show placeholders), only names.
"""
from __future__ import annotations

import argparse
import re
import shlex
from pathlib import Path

import pytest

from conftest import ROOT
from pointdifformer_ros import cli

SHELL_TAGS = {"", "bash", "sh", "shell", "console", "zsh"}
SEPARATORS = {"&&", "||", "|", ";", "&", "(", ")", ";;"}
FENCE = re.compile(r"^\s*(```+|~~~+)\s*([\w+-]*)")


def shell_lines(text: str) -> list[tuple[int, str]]:
    """(line number, logical line) of README's shell code blocks."""
    out: list[tuple[int, str]] = []
    fence, pending, start = None, "", 0
    for number, line in enumerate(text.splitlines(), 1):
        match = FENCE.match(line)
        if fence is None:
            if match:
                fence = (match.group(1), match.group(2).lower() in SHELL_TAGS)
            continue
        if match and match.group(1).startswith(fence[0]) and not match.group(2):
            fence = None
            continue
        if not fence[1]:
            continue
        start = start or number
        pending += line.rstrip()[:-1] + " " if line.rstrip().endswith("\\") else line
        if not line.rstrip().endswith("\\"):
            out.append((start, pending.strip().removeprefix("$ ")))
            pending, start = "", 0
    return out


def commands(tokens: list[str]) -> list[list[str]]:
    """The simple commands of a tokenised shell line."""
    out, current = [], []
    for token in tokens:
        if token in SEPARATORS:
            out.append(current)
            current = []
        else:
            current.append(token)
    return [c for c in out + [current] if c]


def tokenise(line: str) -> list[str]:
    lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    return list(lexer)


def cli_arguments(command: list[str]) -> list[str] | None:
    """The arguments after ``pointdifformer`` (any path to it, or ``-m pointdifformer_ros.cli``); None if
    the command is not the CLI (nor a report's row, ``pointdifformer 200 0.57 ...``, in a block of output)."""
    for k, token in enumerate(command):
        module = k > 0 and token == "pointdifformer_ros.cli" and command[k - 1] == "-m"
        if Path(token).name == "pointdifformer" or module:
            args = command[k + 1:]
            return args if not args or re.match(r"-|[a-z]", args[0]) else None
    return None


def flag_problems(args: list[str]) -> list[str]:
    """What does not parse in ``pointdifformer ARGS``: the subcommand, a nested one, or a flag."""
    if not args or args[0].startswith("-"):  # the top-level help
        return [f"no flag {a}" for a in args if a not in ("-h", "--help")]
    if args[0] not in cli.SUBCOMMANDS:
        return [f"no subcommand {args[0]!r} (known: {', '.join(cli.SUBCOMMANDS)})"]
    parser = next(a for a in cli._build_parser(args[0])._actions
                  if isinstance(a, argparse._SubParsersAction)).choices[args[0]]
    chain, problems = f"pointdifformer {args[0]}", []
    for token in args[1:]:
        nested = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if nested and not token.startswith("-"):
            if token not in nested[0].choices:
                problems.append(f"`{chain}` has no {token!r} (known: {', '.join(nested[0].choices)})")
                break
            parser, chain = nested[0].choices[token], f"{chain} {token}"
        elif token.startswith("-") and not re.match(r"-\d", token):
            flag = token.split("=", 1)[0]
            if flag not in parser._option_string_actions:
                problems.append(f"`{chain}` has no flag {flag}")
    return problems


def make_targets() -> set[str]:
    text = (ROOT / "Makefile").read_text()
    return set(re.findall(r"^([\w.-]+)\s*:(?!=)", text, re.M))


def command_problems(path: Path) -> tuple[int, list[str]]:
    """(commands checked, what does not parse) in the shell code blocks of ``path``."""
    targets, name = make_targets(), path.relative_to(ROOT)
    problems, checked = [], 0
    for number, line in shell_lines(path.read_text()):
        try:
            tokens = tokenise(line)
        except ValueError as exc:
            if "pointdifformer" in line or "make" in line:
                problems.append(f"{name}:{number}: cannot split `{line}` ({exc})")
            continue
        for command in commands(tokens):
            args = cli_arguments(command)
            if args is not None:
                checked += 1
                problems += [f"{name}:{number}: `{shlex.join(command)}`: {p}" for p in flag_problems(args)]
            elif command[0] == "make":
                checked += 1
                problems += [f"{name}:{number}: `{shlex.join(command)}`: the Makefile has no target {t!r}"
                             for t in command[1:] if not t.startswith("-") and "=" not in t and t not in targets]
    return checked, problems


def test_readme_commands_parse():
    checked, problems = command_problems(ROOT / "README.md")
    assert checked, "README.md shows no `pointdifformer ...` or `make ...` command in a shell code block"
    assert not problems, "README commands that no longer parse:\n" + "\n".join(problems)


@pytest.mark.parametrize("doc", sorted((ROOT / "docs").glob("*.md")), ids=lambda p: p.name)
def test_docs_commands_parse(doc):
    """The same for docs/*.md, where README's sections may move."""
    assert not (problems := command_problems(doc)[1]), "commands that no longer parse:\n" + "\n".join(problems)


def test_the_checker_catches_a_bad_command():
    assert flag_problems(["replay", "x", "--out", "o", "--seed=3"]) == []
    assert flag_problems(["convert", "kitti", "root", "--sequence", "00", "--out", "k.mcap"]) == []
    assert flag_problems(["replay", "--no-such-flag"]) == ["`pointdifformer replay` has no flag --no-such-flag"]
    assert "no subcommand 'replya'" in flag_problems(["replya"])[0]
    assert "has no 'kiti'" in flag_problems(["convert", "kiti", "root"])[0]
    lines = shell_lines("text\n```bash\nA=1 .venv/bin/pointdifformer replay \\\n  --limit 5 | tee x  # c\n```\n"
                        "```python\npointdifformer --bad\n```\n")
    assert lines == [(3, "A=1 .venv/bin/pointdifformer replay    --limit 5 | tee x  # c")]
    assert [cli_arguments(c) for c in commands(tokenise(lines[0][1]))] == [["replay", "--limit", "5"], None]
    assert cli_arguments(tokenise("pointdifformer 200 0.57 0.76")) is None  # a report's row
    assert flag_problems([]) == flag_problems(["--help"]) == []
    assert {"demo", "test", "venv"} <= make_targets()
