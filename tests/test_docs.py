"""The docs stay true: links and named paths exist, the quickstart runs, the shown flags parse.

Covers README.md and docs/*.md:

* every relative markdown link, and every repo path in inline code (``sb3_rpmat/rpmat.py``,
  ``results/ant/``), names a file or folder of this checkout, and a link's ``#anchor`` names a
  heading of the page it points to (GitHub's heading ids);
* the scripts that commands in code blocks run (``python benchmarks/x.py``, ``bash experiments/y.sh``) exist;
* every option that a ``python train.py`` / ``evaluate.py`` / ``sweep.py`` line of a code block
  shows is an option of that script's argument parser;
* the README's first Python block runs (at a budget of a few hundred steps) and saves a model
  that ``PPO.load`` opens.
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from unittest import mock

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SCRIPTS = ("train", "evaluate", "sweep")

FENCE = re.compile(r"^```([\w+-]*)[^\n]*\n(.*?)^```", re.S | re.M)
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
INLINE = re.compile(r"`([^`\n]+)`")
PATH = re.compile(r"[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*/?")
#: inline code with one of these endings is a file name; with a "/" it is a repo path
FILE_ENDINGS = (".py", ".md", ".yml", ".yaml", ".sh", ".txt", ".cfg", ".toml", ".json", ".png", ".mp4", ".csv")
#: first segments of paths that a command writes (run folders, reports), not files of the repo
OUTPUT_ROOTS = {"logs", "report", "out", "tmp", "runs"}
#: first segments of logger tags (TensorBoard scalars such as ``order/entropy_share``), not paths
LOGGER_TAGS = {"order", "roles", "train", "rollout", "eval", "time"}
#: files of a run or sweep folder, named without a folder in the docs
RUN_FILES = {"config.yml", "command.txt", "best.yml", "summary.md", "summary.csv", "report.md", "options.json",
             "final_scores.csv", "learning_curves.png", "curves.png", "credit.csv", "credit.json", "credit.png",
             "evaluate.txt", "orders.png", "train.log", "start_points.yml", "NOTE.md", "order_table.md",
             "performance_profiles.png", "liveness.png", "liveness.csv"}
OPTION = re.compile(r"(?<![\w-])(--?[A-Za-z][\w-]*)")


def _read(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def _blocks(text: str) -> list[tuple[str, str]]:
    """Fenced code blocks as ``(language, body)``."""
    return [(m.group(1), m.group(2)) for m in FENCE.finditer(text)]


def _prose(text: str) -> str:
    """The text outside fenced code blocks."""
    return FENCE.sub("", text)


def _anchors(page: Path) -> set[str]:
    """The ids GitHub gives the page's headings: lower case, punctuation dropped, spaces to hyphens."""
    headings = re.findall(r"^#{1,6}\s+(.+?)\s*$", _prose(_read(page)), re.M)
    return {re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-") for heading in headings}


def _inline_paths(text: str) -> list[str]:
    """Inline-code tokens that name a file or folder of the repo."""
    found = []
    for token in INLINE.findall(_prose(text)):
        token = token.strip()
        if not PATH.fullmatch(token) or token.startswith((".", "-")) or "//" in token:
            continue
        root = token.split("/")[0]
        if "/" in token.rstrip("/"):
            if root in OUTPUT_ROOTS or root in LOGGER_TAGS:
                continue
            found.append(token)
        elif token.endswith(FILE_ENDINGS) and token not in RUN_FILES:
            found.append(token)
        elif token.endswith("/") and root not in OUTPUT_ROOTS | LOGGER_TAGS:
            found.append(token)
    return found


def _command_lines(text: str) -> list[str]:
    """Lines of shell code blocks, continuation lines joined, comments dropped."""
    lines = []
    for lang, body in _blocks(text):
        if lang not in ("", "bash", "sh", "shell", "console"):
            continue
        joined = re.sub(r"\\\n\s*", " ", body)
        for line in joined.splitlines():
            line = line.split(" #")[0].strip()
            if not line.startswith("#") and line:
                lines.append(line)
    return lines


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_links_and_paths_exist(doc: Path) -> None:
    text = _read(doc)
    missing = []
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target):
            continue
        file, _, anchor = target.partition("#")
        path = (doc.parent / file).resolve() if file else doc
        if not path.exists():
            missing.append(f"link {target}")
        elif anchor and path.suffix == ".md" and anchor not in _anchors(path):
            missing.append(f"anchor {target}")
    for token in _inline_paths(text):
        if not (ROOT / token).exists():
            missing.append(f"path `{token}`")
    for line in _command_lines(text):
        match = re.search(r"\b(?:python|bash)\s+((?:[\w.-]+/)*[\w.-]+\.(?:py|sh))\b", line)
        if match and not (ROOT / match.group(1)).exists():
            missing.append(f"script {match.group(1)} in `{line}`")
    assert not missing, f"{doc.relative_to(ROOT)} names what this checkout does not have: {missing}"


def test_docs_pages_are_linked_from_the_readme() -> None:
    readme = _read(ROOT / "README.md")
    linked = {(ROOT / t.split("#")[0]).resolve() for t in LINK.findall(readme) if not re.match(r"[a-z]+:", t)}
    unlinked = [p.name for p in DOCS[1:] if p.resolve() not in linked]
    assert not unlinked, f"docs pages the README does not link: {unlinked}"


def _load_script(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"_docs_{name}", ROOT / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _Captured(Exception):
    def __init__(self, parser: argparse.ArgumentParser) -> None:
        self.parser = parser


def _parser(name: str) -> argparse.ArgumentParser:
    """The script's argument parser, as its ``parse_args`` builds it (or its ``build_parser``, if any)."""
    try:
        module = _load_script(name)
    except ModuleNotFoundError as err:
        if name == "sweep" and "ray" in str(err):
            pytest.skip("sweep.py needs the sweep extra (ray)")
        raise
    for builder in ("build_parser", "make_parser", "get_parser"):
        if callable(getattr(module, builder, None)):
            return getattr(module, builder)()

    def capture(self: argparse.ArgumentParser, *args: object, **kwargs: object) -> None:
        raise _Captured(self)

    with mock.patch.object(argparse.ArgumentParser, "parse_args", capture), \
            mock.patch.object(argparse.ArgumentParser, "parse_known_args", capture):
        try:
            module.parse_args([])
        except _Captured as captured:
            return captured.parser
    raise AssertionError(f"{name}.py's parse_args did not build an argparse parser")


def _shown_options() -> dict[str, set[tuple[str, str]]]:
    """Options each script is shown with in the docs' code blocks: {script: {(option, doc)}}."""
    shown: dict[str, set[tuple[str, str]]] = {name: set() for name in SCRIPTS}
    for doc in DOCS:
        for line in _command_lines(_read(doc)):
            match = re.search(r"\bpython\s+(train|evaluate|sweep)\.py\b(.*)", line)
            if match:
                for option in OPTION.findall(match.group(2)):
                    shown[match.group(1)].add((option, doc.name))
    return shown


SHOWN = _shown_options()


def test_docs_show_every_script() -> None:
    assert all(SHOWN[name] for name in SCRIPTS), {name: len(options) for name, options in SHOWN.items()}


@pytest.mark.parametrize("script", SCRIPTS)
def test_shown_options_exist(script: str) -> None:
    known = set(_parser(script)._option_string_actions)
    unknown = sorted(f"{option} ({doc})" for option, doc in SHOWN[script] if option not in known)
    assert not unknown, f"{script}.py has no such options: {unknown}"


def _unused_imports(code: str) -> list[str]:
    """The names a block of code imports and never uses."""
    tree = ast.parse(code)
    imported = [(alias.asname or alias.name).split(".")[0] for node in ast.walk(tree)
                if isinstance(node, (ast.Import, ast.ImportFrom)) for alias in node.names]
    used = {node.id for node in ast.walk(tree) if isinstance(node, ast.Name)}
    return [name for name in imported if name not in used]


def test_unused_imports_are_found() -> None:
    assert _unused_imports("import os\nfrom a import b, c\nprint(os.sep, c)") == ["b"]


def test_readme_quickstart_runs(tmp_path: Path) -> None:
    python_blocks = [body for lang, body in _blocks(_read(ROOT / "README.md")) if lang == "python"]
    assert python_blocks, "the README has no ```python quickstart"
    code = python_blocks[0]
    unused = _unused_imports(code)
    assert not unused, f"the quickstart imports {unused} without using them"
    small, count = re.subn(r"\.learn\(\s*[\d_]+", ".learn(256", code)
    assert count == 1, "the quickstart should call learn(<steps>) once"
    saved = re.search(r"\.save\(\s*[\"']([^\"']+)[\"']", code)
    assert saved, "the quickstart should save its model"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-c", small], cwd=tmp_path, env=env, capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    zip_path = tmp_path / (saved.group(1) if saved.group(1).endswith(".zip") else saved.group(1) + ".zip")
    assert zip_path.is_file()
    from stable_baselines3 import PPO

    from sb3_rpmat.policies import RPMATPolicy

    assert isinstance(PPO.load(zip_path, device="cpu").policy, RPMATPolicy)
