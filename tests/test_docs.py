"""The documents stay in step with the tree: the README stays a short guide, ARCHITECTURE.md names every
module, and neither the guides nor the code's comments cite tracker numbers, commits or host CPUs.

Those three belong in bench/RESULTS.md, the measurement log, which is not scanned. The rules are
exact patterns (see below), so ordinary prose cannot trip them:
- a tracker reference is the word "issue" or "issues", then optional "#", then a number;
- a commit hash is a standalone run of 7 to 40 lowercase hex digits holding both a digit and a letter
  (standalone: no letter, digit, "_" or "-" right before or after it, so UUIDs, sha256 digests,
  0x literals and plain numbers never match);
- a host CPU is a processor family's name (the list in ``HOST_CPU``); instruction-set names such as
  AVX2 or AVX512-BF16 are features the code tests for and are allowed.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "ss3dctl"
README_MAX_LINES = 250

TRACKER = re.compile(r"\bissues?\s*#?\d+", re.IGNORECASE)
COMMIT = re.compile(r"(?<![\w-])(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}(?![\w-])")
HOST_CPU = re.compile(r"\b(EPYC|Xeon|Ryzen|Threadripper|Opteron|Graviton|Neoverse|Core i[3579]\b|Apple M[1-9]\b)")
RULES = {"a tracker number": TRACKER, "a commit hash": COMMIT, "a host CPU": HOST_CPU}

GUIDES = ["README.md", "ARCHITECTURE.md", "docs/reference.md"]


def problems(text: str, where: str) -> list[str]:
    """One line per match of any rule in ``text`` (``where`` names the file and line it came from)."""
    out = []
    for what, pattern in RULES.items():
        for m in pattern.finditer(text):
            out.append(f"{where}: {what} ({m.group(0)!r})")
    return out


def python_comments(path: Path) -> list[tuple[int, str]]:
    """(line, text) of every comment and every module / class / function docstring of ``path``."""
    src = path.read_text()
    items = [(tok.start[0], tok.string) for tok in tokenize.generate_tokens(io.StringIO(src).readline)
             if tok.type == tokenize.COMMENT]
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc is not None:
                items.append((node.body[0].lineno, doc))
    return items


def make_comments(path: Path) -> list[tuple[int, str]]:
    """(line, text after '#') of every Makefile / shell line holding a comment."""
    return [(i, line.split("#", 1)[1]) for i, line in enumerate(path.read_text().splitlines(), 1) if "#" in line]


def code_files() -> list[Path]:
    files = [p for root in ("ss3dctl", "bench", "tests", "pipelines") for p in sorted((REPO / root).rglob("*.py"))]
    files += sorted((REPO / "pipelines").glob("*.mk")) + [REPO / "Makefile", REPO / ".ci" / "run"]
    return [p for p in files if p.is_file()]


def modules() -> list[str]:
    """Every module under ss3dctl/ as its path from there (``engine/pipeline.py``, ``errors.py``)."""
    return sorted(p.relative_to(PACKAGE).as_posix() for p in PACKAGE.rglob("*.py")
                  if p.name not in ("__init__.py", "__main__.py"))


def test_the_rules_catch_what_they_are_for_and_nothing_else():
    bad = ["see issue 26", "(Issues #9)", "at `b3fb407`", "commit 8fbc12c's parent", "a 2-core AMD EPYC", "Xeon Gold"]
    good = ["a known issue with Ray", "log 7fab2350-7eaf-3b7e-a39d-6937a4c1bede", "0x7fffffff", "1234567 scenes",
            "deadbeef", "sha256 " + "ab12" * 16, "AVX2 and AVX512-BF16 CPUs", "colour #e63946", "issued 3 times"]
    assert all(problems(t, "x") for t in bad), [t for t in bad if not problems(t, "x")]
    assert not any(problems(t, "x") for t in good), [problems(t, "x") for t in good]


def test_readme_is_a_short_guide():
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= README_MAX_LINES, f"README.md has {len(text.splitlines())} lines (at most {README_MAX_LINES})"
    for command in ("make install demo", "make install test"):
        assert re.search(rf"^{command}\b", text, re.MULTILINE), f"README.md lacks the fresh-machine command `{command}`"
    assert "bench/RESULTS.md" in text and (REPO / "bench" / "RESULTS.md").is_file()


@pytest.mark.parametrize("name", GUIDES)
def test_guides_cite_no_tracker_numbers_commits_or_host_cpus(name):
    path = REPO / name
    found = [p for i, line in enumerate(path.read_text().splitlines(), 1) for p in problems(line, f"{name}:{i}")]
    assert not found, "\n".join(found)


def test_code_comments_cite_no_tracker_numbers_commits_or_host_cpus():
    found = []
    for path in code_files():
        comments = python_comments(path) if path.suffix == ".py" else make_comments(path)
        rel = path.relative_to(REPO)
        for line, text in comments:
            found += problems(text, f"{rel}:{line}")
    assert not found, "\n".join(found)


def test_architecture_names_every_module_and_no_module_that_is_gone():
    text = (REPO / "ARCHITECTURE.md").read_text()
    missing = [m for m in modules() if f"`{m}`" not in text]
    assert not missing, f"ARCHITECTURE.md does not name: {', '.join(missing)} (add a '- `PKG/MODULE.py` — ...' line)"
    section = text.split("## Modules", 1)[1].split("\n## ", 1)[0]
    listed = re.findall(r"^- `([\w/]+\.py)`", section, re.MULTILINE)
    assert len(listed) >= len(modules())
    gone = [m for m in listed if not (PACKAGE / m).is_file()]
    assert not gone, f"ARCHITECTURE.md lists modules that do not exist: {', '.join(gone)}"


# ---------------------------------------------------------------- packaging next to a user's stack


def _pyproject() -> dict:
    tomllib = pytest.importorskip("tomllib")
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def test_the_package_accepts_any_recent_torch_and_make_install_pins_the_cpu_build_first():
    project = _pyproject()["project"]
    torch = [d for d in project["dependencies"] if re.match(r"torch\b", d)]
    assert torch == ["torch>=2.1"], torch
    recipe = (REPO / "Makefile").read_text().split("\ninstall:", 1)[1].split("\n\n", 1)[0]
    pins = [i for i, line in enumerate(recipe.splitlines()) if re.search(r"pip install .*torch==\d", line)]
    package = [i for i, line in enumerate(recipe.splitlines()) if re.search(r"pip install .*-e '\.\[test\]'", line)]
    assert pins and package and pins[0] < package[0], "make install must pin torch before installing the package"
    assert project["license"] == "Apache-2.0" and (REPO / "LICENSE").read_text().lstrip().startswith("Apache License")
    assert project.get("classifiers") and project.get("urls")


def test_optional_packages_sit_in_extras_and_are_imported_only_through_optional_module():
    project = _pyproject()["project"]
    core = " ".join(project["dependencies"])
    extras = project["optional-dependencies"]
    for module, extra in (("trimesh", "mesh"), ("ray", "ray")):
        assert module not in core and any(d.startswith(module) for d in extras[extra])
        assert any(d.startswith(module) for d in extras["test"]), f"the tests need {module}: the test extra installs it"
        direct = [f"{p.relative_to(REPO)}:{node.lineno}" for p in PACKAGE.rglob("*.py")
                  for node in ast.walk(ast.parse(p.read_text()))
                  if isinstance(node, (ast.Import, ast.ImportFrom))
                  and any((a.name if isinstance(node, ast.Import) else (node.module or "")).split(".")[0] == module
                          for a in node.names)]
        assert not direct, f"import {module} through errors.optional_module (one line with the pip command): {direct}"
