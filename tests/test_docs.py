"""The user-facing docs say only what is true of the code: every `companion` / `sitl` command they name exists
and takes the options they give it, every command is listed in the README, every `[section] key` of the app
config they name is a real key, every relative link and anchor resolves, and no file names a path of one
machine (the shared folder is written `../shared/...`)."""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import importlib
import re
import typing
from functools import cache
from pathlib import Path

import pytest

from companion.cli.main import COMMANDS as COMPANION_COMMANDS
from sitl.cli import COMMANDS as SITL_COMMANDS

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
#: the docs a user reads; CHANGELOG.md records old releases, so its commands and keys may be gone, but its links
#: must still resolve
USER_DOCS = [
    README,
    ROOT / "models" / "MODEL_CARD.md",
    *sorted((ROOT / "docs").glob("*.md")),
    *sorted((ROOT / "results").glob("*.md")),
]
ALL_DOCS = [
    *USER_DOCS,
    ROOT / "CHANGELOG.md",
    *sorted((ROOT / "deploy").glob("*.md")),
    ROOT / "data" / "real_photos" / "README.md",
]
PROGRAMS = {"companion": COMPANION_COMMANDS, "sitl": SITL_COMMANDS}


def _rel(p: Path) -> str:
    return str(p.relative_to(ROOT))


# ---- commands -------------------------------------------------------------------------------------------
_INLINE = re.compile(r"`([^`\n]+)`")
_FENCE = re.compile(r"^```[^\n]*\n(.*?)^```", re.S | re.M)
_CMD = re.compile(r"^(?:\./dev sh )?(companion|sitl) ([a-z][a-z0-9-]*)((?: .*)?)$")
_COMMENT = re.compile(r"<!--.*?-->", re.S)  # notes for the editors, e.g. a command still to come


def _normalise(cmd: str) -> str:
    cmd = cmd.strip()
    return "sitl fly" + cmd[len("./dev fly") :] if cmd.startswith("./dev fly") else cmd


def command_mentions(text: str) -> list[tuple[str, str, list[str]]]:
    """(program, sub-command, --options) for each command line in backticks or in a fenced block."""
    text = _COMMENT.sub("", text)
    candidates = [m.group(1) for m in _INLINE.finditer(_FENCE.sub("", text))]
    for block in _FENCE.findall(text):
        candidates += block.replace("\\\n", " ").splitlines()
    found = []
    for c in candidates:
        m = _CMD.match(_normalise(c.split("#", 1)[0]))
        if m:
            options = re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", m.group(3))
            found.append((m.group(1), m.group(2), options))
    return found


@cache
def options_of(program: str, command: str) -> frozenset[str]:
    module = importlib.import_module(PROGRAMS[program][command])
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return frozenset(o for a in parser._actions for o in a.option_strings)


@pytest.mark.parametrize("doc", USER_DOCS, ids=_rel)
def test_every_command_named_exists_with_its_options(doc: Path) -> None:
    mentions = command_mentions(doc.read_text(encoding="utf-8"))
    for program, command, options in mentions:
        assert command in PROGRAMS[program], f"{_rel(doc)}: `{program} {command}` is not a {program} command"
        unknown = sorted(set(options) - options_of(program, command))
        assert not unknown, f"{_rel(doc)}: `{program} {command}` has no option {', '.join(unknown)}"


def test_command_parser_sees_inline_and_block_commands() -> None:
    text = (
        "Run `./dev fly --offline` or `sitl paper-eval [--quick]`.\n"
        "```bash\ncompanion train --data D \\\n    --epochs 4  # x\n```\n"
    )
    assert command_mentions(text) == [
        ("sitl", "fly", ["--offline"]),
        ("sitl", "paper-eval", ["--quick"]),
        ("companion", "train", ["--data", "--epochs"]),
    ]


def _section(text: str, title: str) -> str:
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert m, f"README.md has no '## {title}' section"
    return m.group(1)


def test_readme_lists_every_command() -> None:
    listed: set[tuple[str, str]] = set()
    for row in _section(README.read_text(encoding="utf-8"), "Commands").splitlines():
        if not row.startswith("| `"):
            continue
        program = None
        for token in _INLINE.findall(row.split("|")[1]):
            words = token.split()
            if words[0] in PROGRAMS:
                program, words = words[0], words[1:]
            if program and words:
                listed.add((program, words[0]))
    everything = {(p, c) for p, cmds in PROGRAMS.items() for c in cmds}
    assert not everything - listed, f"README.md '## Commands' misses {sorted(everything - listed)}"
    assert not listed - everything, f"README.md '## Commands' lists {sorted(listed - everything)}, not commands"


# ---- config keys ----------------------------------------------------------------------------------------
_KEY = re.compile(r"^\[([a-z][a-z_.]*)\] ([a-z_*]+)")


@cache
def config_sections() -> dict[str, frozenset[str]]:
    """App-config section -> its keys, from the typed config tree: the sections read straight into one dataclass
    (``camera``, its ``mount``, ``turbine`` and ``log`` are read key by key into several, so they are left out)."""
    from companion.io.config import AppConfig

    sections = {}
    for name, hint in typing.get_type_hints(AppConfig).items():
        if dataclasses.is_dataclass(hint) and name not in {"camera", "mount", "turbine", "log"}:
            keys = frozenset(f.name for f in dataclasses.fields(hint))
            sections[{"stream": "camera.stream", "mount": "camera.mount"}.get(name, name)] = keys
    return sections


@pytest.mark.parametrize("doc", USER_DOCS, ids=_rel)
def test_every_config_key_named_exists(doc: Path) -> None:
    sections = config_sections()
    assert {"graph", "search", "filter", "health"} <= set(sections)
    for token in _INLINE.findall(doc.read_text(encoding="utf-8")):
        m = _KEY.match(token)
        if not m or m.group(1) not in sections:  # not an app-config key (a scenario's [plan], say)
            continue
        section, key = m.groups()
        assert fnmatch.filter(sections[section], key), f"{_rel(doc)}: `[{section}] {key}` is not a config key"


# ---- links and paths ------------------------------------------------------------------------------------
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def github_anchor(heading: str) -> str:
    """The id GitHub gives a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors_of(path: Path) -> set[str]:
    text = _FENCE.sub("", path.read_text(encoding="utf-8"))
    seen: dict[str, int] = {}
    out = set()
    for h in re.findall(r"^#{1,6} (.+)$", text, re.M):
        a = github_anchor(h)
        out.add(a if a not in seen else f"{a}-{seen[a]}")
        seen[a] = seen.get(a, 0) + 1
    return out


def test_github_anchor() -> None:
    assert (
        github_anchor("6. Camera latency (`[camera.stream] latency_usec`)")
        == "6-camera-latency-camerastream-latency_usec"
    )
    assert github_anchor("Licence and citation") == "licence-and-citation"


@pytest.mark.parametrize("doc", ALL_DOCS, ids=_rel)
def test_links_resolve(doc: Path) -> None:
    for target in _LINK.findall(_FENCE.sub("", doc.read_text(encoding="utf-8"))):
        if re.match(r"[a-z]+:", target):
            continue  # a web address
        path_part, _, anchor = target.partition("#")
        dest = (doc.parent / path_part).resolve() if path_part else doc
        assert dest.is_relative_to(ROOT), f"{_rel(doc)}: link {target} leaves the repository"
        assert dest.exists(), f"{_rel(doc)}: link {target} points nowhere"
        if anchor:
            assert dest.suffix == ".md", f"{_rel(doc)}: anchor on a file that is not markdown: {target}"
            assert anchor in anchors_of(dest), f"{_rel(doc)}: {_rel(dest)} has no heading #{anchor}"


@pytest.mark.parametrize("doc", ALL_DOCS, ids=_rel)
def test_no_machine_paths(doc: Path) -> None:
    hits = re.findall(r"(?:/work/|/home/|/Users/|[A-Z]:\\\\)\S*", doc.read_text(encoding="utf-8"))
    assert not hits, f"{_rel(doc)}: machine paths {hits} (write ../shared/... for the shared folder)"
