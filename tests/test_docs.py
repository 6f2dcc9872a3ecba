"""The documentation cannot drift: every relative link in README.md, docs/ and the package
READMEs resolves, the generated references (docs/reference/cli.md from the parsers,
docs/reference/api.md from the docstrings, docs/reference/missions.md from the mission schema)
match what they are made from, and the how-to's worked example flies."""

from __future__ import annotations

import re
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mavquad", "sitl", "studies", "missions", "tests", "bench")
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").rglob("*.md"),
                *(page for d in PACKAGES for page in (ROOT / d).rglob("*.md"))])

#: Pages linked to that other branches write (issue 25); drop a name once its page is on main.
PENDING = {"docs/results/test_suite.md"}

LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.M | re.S)


def _anchors(page: Path) -> set:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    text = FENCE.sub("", page.read_text(encoding="utf-8"))
    seen: dict = {}
    out = set()
    for title in re.findall(r"^#{1,6}\s+(.*?)\s*#*\s*$", text, re.M):
        slug = re.sub(r"[^\w\- ]", "", title.lower().replace("`", "")).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def _links(page: Path):
    text = FENCE.sub("", page.read_text(encoding="utf-8"))
    text = re.sub(r"`[^`\n]*`", "", text)  # inline code is not a link
    for m in LINK.finditer(text):
        target = m.group(1) or m.group(2)
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):
            continue  # http:, https:, mailto:
        yield target


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    broken = []
    for target in _links(page):
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        rel = dest.relative_to(ROOT).as_posix() if dest.is_relative_to(ROOT) else str(dest)
        if rel in PENDING:
            continue
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{target}: no heading with anchor #{anchor}")
    assert not broken, f"{page.relative_to(ROOT)}:\n  " + "\n  ".join(broken)


@pytest.mark.parametrize("page, render", [("cli.md", "render"), ("api.md", "render_api"),
                                          ("missions.md", "render_missions")])
def test_generated_reference_is_up_to_date(page, render):
    generated = runpy.run_path(str(ROOT / "docs" / "gen_reference.py"))[render]()
    committed = (ROOT / "docs" / "reference" / page).read_text(encoding="utf-8")
    assert committed == generated, f"docs/reference/{page} is out of date: run python docs/gen_reference.py"


def test_cli_reference_check_command():
    done = subprocess.run([sys.executable, str(ROOT / "docs" / "gen_reference.py"), "--check"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_cli_reference_names_every_command():
    from mavquad.cli import build_parser

    text = (ROOT / "docs" / "reference" / "cli.md").read_text(encoding="utf-8")
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, cmd in sub.choices.items():
        assert f"`mavquad {name}`" in text
        for action in cmd._actions:
            for flag in action.option_strings:
                if flag not in ("-h", "--help"):
                    assert f"{flag}" in text, f"mavquad {name} {flag} missing from docs/reference/cli.md"


def test_howto_controller_example_flies(tmp_path):
    """docs/howto/controller.md's worked example: a controller of one's own, registered and flown."""
    example = ROOT / "docs" / "howto" / "examples"
    done = subprocess.run([sys.executable, str(example / "pd_controller.py"), str(example / "pd_waypoint.toml"),
                           "--out", str(tmp_path / "pd"), "--no-figures", "-q"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "pd_waypoint over MAVLink (the built-in SITL (lockstep)): completed" in done.stdout
    final = float(re.search(r"final error\s+([\d.]+) m", done.stdout).group(1))
    assert final < 0.05
