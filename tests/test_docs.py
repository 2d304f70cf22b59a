"""The README and docs/ say what is true: the CLI reference is the parser's, every Python snippet runs
as written and asserts what the text claims, the documented keys and events are the code's, and the
quick start names files `make demo` writes."""

from __future__ import annotations

import json
import re
import signal
import sys
import time
from pathlib import Path

import pytest
from conftest import run_cli

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import cli_reference  # noqa: E402

README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
PAGES = [README, *DOCS]
#: Wall-time budget of one snippet, s: every snippet is meant to take a few seconds (tiny episodes and datasets).
SNIPPET_SECONDS = 60
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.S | re.M)


def fenced(path: Path, language: str) -> list[tuple[int, str]]:
    """`(line, code)` of every fenced block of `language` in `path`."""
    text = path.read_text()
    return [(text[: m.start()].count("\n") + 1, m.group(2)) for m in FENCE.finditer(text) if m.group(1) == language]


SNIPPETS = [(page, line, code) for page in PAGES for line, code in fenced(page, "python")]


def test_cli_reference_is_the_parser():
    assert (ROOT / "docs" / "cli.md").read_text() == cli_reference.render(), "docs/cli.md is stale: run python tools/cli_reference.py"


@pytest.mark.slow
@pytest.mark.parametrize(("page", "line", "code"), SNIPPETS, ids=[f"{p.relative_to(ROOT)}:{n}" for p, n, _ in SNIPPETS])
def test_python_snippet_runs_as_written(page, line, code, tmp_path, monkeypatch):
    """Each ```python block, alone: a fresh namespace, a temp dir as cwd, a time budget."""
    monkeypatch.chdir(tmp_path)

    def too_long(signum, frame):
        raise TimeoutError(f"{page.name}:{line}: the snippet ran longer than {SNIPPET_SECONDS} s")

    old = signal.signal(signal.SIGALRM, too_long)
    signal.alarm(SNIPPET_SECONDS)
    t0 = time.monotonic()
    try:
        exec(compile(code, f"{page.relative_to(ROOT)}:{line}", "exec"), {"__name__": "__snippet__"})
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    assert time.monotonic() - t0 < SNIPPET_SECONDS


def test_there_are_snippets_on_the_pages_that_promise_them():
    pages = {p.name for p, _, _ in SNIPPETS}
    assert {"estimation.md", "control.md", "learning.md", "plant.md"} <= pages, pages


def test_readme_is_a_guide():
    text = README.read_text()
    assert len(text) <= 10_000, f"README.md has {len(text)} characters; the reference belongs in docs/"
    first = FENCE.search(text)
    assert first and text[: first.start()].strip() == "# tnctl", "the README starts with its quick-start commands"
    assert "make demo" in first.group(2) and "make test" in first.group(2)


def anchors(page: Path) -> set[str]:
    """The heading anchors GitHub makes for a page: lower case, punctuation dropped, spaces to hyphens."""
    out = set()
    for heading in re.findall(r"^#+ (.+)$", FENCE.sub("", page.read_text()), flags=re.M):
        out.add(re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-"))
    return out


def test_relative_links_point_at_files_and_headings():
    for page in PAGES:
        for target, anchor in re.findall(r"\]\(([^)#\s]*)(?:#([^)\s]*))?\)", page.read_text()):
            if "://" in target or target.startswith("mailto:"):
                continue
            linked = page.parent / target if target else page
            assert linked.exists(), f"{page.relative_to(ROOT)} links to {target}, which does not exist"
            if anchor and linked.suffix == ".md":
                assert anchor in anchors(linked), f"{page.relative_to(ROOT)} links to {target}#{anchor}: no such heading"


def test_licence_and_citation():
    import tnctl

    yaml = pytest.importorskip("yaml")  # installed with the ray extra (make test)

    assert (ROOT / "LICENSE").read_text().startswith("MIT License\n\nCopyright (c) 2026 the tnctl developers\n")
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["type"] == "software" and cff["version"] == tnctl.__version__  # the one version source
    paper = cff["preferred-citation"]
    assert paper["title"].startswith("Tustin neural networks") and [a["family-names"] for a in paper["authors"]] == [
        "Pozzoli",
        "Gallieri",
        "Scattolini",
    ]
    assert "CITATION.cff" in README.read_text() and "LICENSE" in README.read_text()


def test_the_docs_index_lists_every_page():
    index = (ROOT / "docs" / "index.md").read_text()
    for page in DOCS:
        if page.name != "index.md":
            assert f"({page.name})" in index, f"docs/index.md does not link {page.name}"
    assert "(architecture.md)" in index


@pytest.mark.slow
def test_the_quick_start_views_a_file_make_demo_writes(quick_demo):
    """The `rerun` commands of the README name files the demo writes (a quick demo here, same names)."""
    views = set(re.findall(r"rerun (runs/\S+\.rrd)", README.read_text()))
    assert views, "the README names no recording to open"
    makefile = (ROOT / "Makefile").read_text()
    base, code, _, err = quick_demo
    assert code == 0, err
    for path in views:
        assert (base / path).is_file() or f"--rrd {path}" in makefile, f"README says rerun {path}; make demo does not write it"


def _table(page: str, marker: str) -> list[list[str]]:
    """The rows of the table after `<!-- marker -->` on a docs page, cells stripped of backticks."""
    text = (ROOT / "docs" / page).read_text().split(f"<!-- {marker} -->", 1)[1]
    rows = []
    for ln in text.splitlines()[1:]:
        if not ln.startswith("|"):
            break
        rows.append([c.strip().strip("`") for c in ln.strip().strip("|").split("|")])
    return rows[2:]  # header and rule


def test_documented_event_levels_are_the_code_s():
    from tnctl.viz.events import EVENT_LEVELS

    assert {r[0]: r[1] for r in _table("recordings.md", "event-levels")} == EVENT_LEVELS


def test_documented_property_groups_are_the_code_s():
    from tnctl.viz.recording import PROPERTY_GROUPS

    assert [r[0] for r in _table("recordings.md", "property-groups")] == list(PROPERTY_GROUPS)


def test_documented_control_json_keys_are_what_control_writes(tmp_path, capsys):
    js = tmp_path / "c.json"
    code, _, err = run_cli(["control", "--estimator", "jukf", "--duration", "1.2", "--json", js], capsys)
    assert code in (0, 1), err
    documented = {k.strip() for r in _table("control.md", "control-json-keys") for k in r[0].replace("`", "").split(",")}
    assert documented == set(json.loads(js.read_text())), "docs/control.md's table of control --json keys"


def test_the_cli_reference_script_checks_and_writes(tmp_path, monkeypatch, capsys):
    """`tools/cli_reference.py --check` passes on the shipped page and fails on a stale one, which a run rewrites."""
    assert cli_reference.main(["--check"]) == 0 and "up to date" in capsys.readouterr().out
    stale = tmp_path / "docs" / "cli.md"
    stale.parent.mkdir()
    stale.write_text("old\n")
    monkeypatch.setattr(cli_reference, "OUT", stale)
    monkeypatch.setattr(cli_reference, "ROOT", tmp_path)
    assert cli_reference.main(["--check"]) == 1 and "differs" in capsys.readouterr().out
    assert cli_reference.main([]) == 0 and stale.read_text() == (ROOT / "docs" / "cli.md").read_text()
