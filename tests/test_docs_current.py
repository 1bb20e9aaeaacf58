"""The documentation's computed figures are the program's: every quick block between
``<!-- generated: NAME -->`` marks (the shipped protocols' points and lab times, the quick start's
points) is what docs/generate.py makes from the code now. The fit table is checked in
test_readme_fits, which runs the figure protocols anyway."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(120)


def _generate():
    spec = importlib.util.spec_from_file_location("docs_generate", ROOT / "docs" / "generate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_quick_generated_block_is_current():
    generate = _generate()
    quick = set(generate.generators()) - generate.SLOW
    stale = generate.stale_blocks(names=quick)
    assert stale == [], f"stale: {stale}; rewrite with: python docs/generate.py"


def test_the_blocks_are_where_the_docs_say():
    generate = _generate()
    found = {name for doc in generate.DOCUMENTS for name in generate.blocks(ROOT / doc)}
    assert found == {"protocols", "quickstart-points", "fits", "visits", "summary-columns", "points-columns"}


def test_a_stale_block_is_found(tmp_path, monkeypatch):
    generate = _generate()
    doc = tmp_path / "README.md"
    doc.write_text("x\n<!-- generated: protocols -->\n| old |\n<!-- end generated -->\n")
    monkeypatch.setattr(generate, "ROOT", tmp_path)
    monkeypatch.setattr(generate, "DOCUMENTS", ("README.md",))
    assert generate.stale_blocks(names={"protocols"}) == ["README.md: protocols"]
    generate.stale_blocks(names={"protocols"}, write=True)
    assert generate.stale_blocks(names={"protocols"}) == []
    assert "`quickstart`" in doc.read_text()


def test_the_readme_is_a_newcomers_page():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 250, len(lines)
    for target in ("docs/user-guide.md", "docs/data.md", "docs/hardware.md", "docs/dem.md", "docs/benchmarks.md"):
        assert target in "\n".join(lines) and (ROOT / target).is_file()


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens."""
    import re

    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_every_link_between_the_docs_leads_somewhere():
    import re

    broken = []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)\s]+)\)", doc.read_text()):
            if re.match(r"[a-z]+:", target):
                continue  # a URL
            path, _, anchor = target.partition("#")
            dest = (doc.parent / path).resolve() if path else doc
            if not dest.exists():
                broken.append(f"{doc.name}: {target}")
            elif anchor and dest.suffix == ".md":
                headings = re.findall(r"^#+ (.+)$", dest.read_text(), re.M)
                if anchor not in {_slug(h) for h in headings}:
                    broken.append(f"{doc.name}: {target} (no such heading)")
    assert broken == []


def test_the_code_cites_only_documents_the_repository_holds():
    """A docstring that sends a reader to a document names one the repository has (issue 31:
    labflux/control.py cited a reference file that was never in it)."""
    import re

    missing = []
    for path in [*(ROOT / "labflux").rglob("*.py"), *(ROOT / "drivers").rglob("*.py")]:
        for cited in re.findall(r"(?<![\w/.])((?:docs|reference)/[\w./-]+\.md)", path.read_text()):
            if not (ROOT / cited).is_file():
                missing.append(f"{path.relative_to(ROOT)}: {cited}")
    assert missing == []


def test_the_quick_starts_lab_time_in_the_readmes_words_is_the_planners():
    """The install paragraph states the quick start's lab time in words; it is the table's (the
    planner's) figure, not a number typed once."""
    from labflux.cli.protocols import shipped_rows

    (row,) = [r for r in shipped_rows() if r.name == "quickstart"]
    assert f"{row.lab_time} of lab time" in " ".join((ROOT / "README.md").read_text().split())
