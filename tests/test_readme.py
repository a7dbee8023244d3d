"""README promises: it stays short, its Quickstart commands are the ones CI runs, its Python example needs one import,
its links (and those of docs/) lead somewhere, and the generated CLI reference (docs/cli.md) matches --help."""

import functools
import re

import pytest

from poserefine.cli.reference import CLI_DOC, cli_doc
from tests.conftest import REPO

README = REPO / "README.md"


def test_cli_reference_in_sync_with_help():
    assert CLI_DOC == REPO / "docs" / "cli.md"
    assert CLI_DOC.read_text() == cli_doc(), "run: python -m poserefine.cli.reference"


def test_ci_runs_the_readme_test_command_verbatim():
    readme = README.read_text()
    commands = re.findall(r"```bash\n(.*?)\n```", readme.split("## Quickstart", 1)[1].split("\n## ", 1)[0], re.S)
    assert len(commands) == 2, commands
    ci = (REPO / ".ci" / "run").read_text()
    assert commands[1].strip() in ci.splitlines()


def test_readme_is_short():
    assert len(README.read_text()) <= 12_000


def github_anchor(heading: str) -> str:
    """The id GitHub gives a Markdown heading: lower case, punctuation but ``-`` and ``_`` dropped, spaces to ``-``."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_relative_links_of_readme_and_docs_exist():
    pages = [README, *sorted((REPO / "docs").rglob("*.md"))]
    for page in pages:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"[a-z]+:", target):
                continue  # a web address
            file, _, anchor = target.partition("#")
            path = (page.parent / file).resolve() if file else page
            assert path.exists(), f"{page.relative_to(REPO)} links to missing {target}"
            if anchor and path.suffix == ".md":
                headings = re.findall(r"^#+ (.*)$", path.read_text(), re.M)
                assert anchor in {github_anchor(h) for h in headings}, f"{page.relative_to(REPO)}: no heading for {target}"


def test_python_example_imports_from_the_public_api_in_one_line():
    import poserefine

    code = re.search(r"```python\n(.*?)```", README.read_text(), re.S).group(1)
    imports = [line for line in code.splitlines() if re.match(r"\s*(from|import) ", line)]
    assert len(imports) == 1 and imports[0].startswith("from poserefine import "), imports
    names = [n.strip() for n in imports[0].removeprefix("from poserefine import ").split(",")]
    assert set(names) <= set(poserefine.__all__), set(names) - set(poserefine.__all__)


def architecture_modules() -> set[str]:
    """Paths (from the repository root) of the modules docs/architecture.md lists: the first cell of each table row,
    read against its section's folder(s) (``### `poserefine/io/` ...``)."""
    listed, folders = set(), []
    for line in (REPO / "docs" / "architecture.md").read_text().splitlines():
        if line.startswith("### "):
            folders = [f for f in re.findall(r"`([\w/]+/)`", line)]
        elif line.startswith("| `") and folders:
            for name in re.findall(r"`([\w/]+\.py)`", line.split("|")[1]):
                listed.add(folders[0] + name if len(folders) == 1 else folders[0].split("/")[0] + "/" + name)
    return listed


def test_architecture_page_lists_every_module():
    listed = architecture_modules()
    for path in sorted([*(REPO / "poserefine").rglob("*.py"), *(REPO / "cli").glob("*.py")]):
        rel = path.relative_to(REPO).as_posix()
        if path.name == "__init__.py" and (rel.count("/") > 1 or not path.read_text().strip()):
            continue  # a subpackage's __init__ only re-exports; an empty one holds nothing
        assert rel in listed, f"docs/architecture.md does not list {rel}"
    assert all((REPO / p).exists() for p in listed), sorted(p for p in listed if not (REPO / p).exists())


def test_architecture_picture_names_existing_modules(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("architecture_diagram", REPO / "scripts" / "architecture_diagram.py")
    diagram = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(diagram)
    for _, _, modules in diagram.STEPS:
        package = ""
        for name in re.split(r"[,\s]+", re.sub(r"\(.*?\)", "", modules)):
            if not name:
                continue
            package, module = (package, name[1:]) if name.startswith(".") else name.split(".")
            assert (REPO / "poserefine" / package / f"{module}.py").exists(), name
    out = diagram.draw(tmp_path / "architecture.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# Sections whose figures are settings, formats and promises rather than measurements: nothing to trace to a log.
UNMEASURED_SECTIONS = ("Refine one frame", "Refine a dataset", "Study the loss", "What you can rely on",
                       "Conventions", "Python", "Documentation")
FIGURE = re.compile(r"(?<![\w.])\d+(?:\.\d+)?\s*(?:%|s\b|ms\b|mm\b|cm\b|deg\b|x\b|d\b)")
METRIC_NAMES = ("5 deg 5 cm",)  # names with numbers in them, not figures
NUMBER = re.compile(r"\d+(?:\.\d+)?")
LINK = re.compile(r"\[([^\]]*)\]\(([^)\s]+)\)")


def measured_blocks(page) -> list[tuple[str, str]]:
    """(section, text) of each paragraph or bullet of ``page`` outside code blocks and the unmeasured sections."""
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    blocks, section = [], ""
    for chunk in re.split(r"\n\s*\n|\n(?=- )", text):
        heading = re.match(r"#+ (.*)", chunk.strip())
        if heading:
            section = heading.group(1)
            continue
        if section not in UNMEASURED_SECTIONS and chunk.strip():
            blocks.append((section, chunk))
    return blocks


EVIDENCE_SUFFIXES = (".log", ".md", ".csv")


def linked_files(page, block: str) -> list:
    """The repository files ``block`` links to (no web addresses, no folders)."""
    paths = [(page.parent / target.partition("#")[0]).resolve() for _, target in LINK.findall(block)
             if not re.match(r"[a-z]+:", target) and target.partition("#")[0]]
    return [p for p in paths if not p.is_dir()]


def evidence_logs(page, block: str) -> list:
    return [p for p in linked_files(page, block) if "evidence" in p.parts and p.suffix in EVIDENCE_SUFFIXES]


def check_figures_against_logs(page) -> list[str]:
    """Every measured figure of ``page`` sits in a block that links the log(s) it came from, and every number of
    that block (link targets left out) appears among the numbers of those logs or of the other files the block
    links (the benchmark whose settings, such as its perturbation levels, it names)."""
    problems = []
    for section, block in measured_blocks(page):
        logs = evidence_logs(page, block)
        prose = LINK.sub(lambda m: m.group(1) if re.match(r"[a-z]+:", m.group(2)) else "", block)
        if not logs:
            if FIGURE.search(functools.reduce(lambda text, name: text.replace(name, ""), METRIC_NAMES, prose)):
                problems.append(f"{section}: figures without a log: {block.strip()[:90]!r}")
            continue
        sources = linked_files(page, block)
        missing = [p for p in sources if not p.exists()]
        if missing:
            problems.append(f"{section}: missing file {missing}")
            continue
        logged = set(NUMBER.findall(" ".join(p.read_text() for p in sources)))
        absent = [n for n in NUMBER.findall(prose) if n not in logged]
        if absent:
            problems.append(f"{section}: {absent} not in {[p.name for p in logs]}: {block.strip()[:90]!r}")
    return problems


def test_every_readme_figure_appears_in_the_log_it_links():
    """No hand-edited figure: each measured number of the README is printed by the command whose log it links
    (scripts/readme_evidence.sh reruns them)."""
    problems = check_figures_against_logs(README)
    assert not problems, "\n".join(problems)


def test_the_figure_check_catches_a_figure_the_log_does_not_hold(tmp_path):
    log = tmp_path / "evidence" / "run.log"
    log.parent.mkdir()
    log.write_text("# command: bench\nmedian 0.49 deg, ICP 0.54 deg\n")
    page = tmp_path / "page.md"
    page.write_text("## What works\n\n- median 0.49 deg (ICP 0.54) ([log](evidence/run.log))\n"
                    "- median 0.48 deg ([log](evidence/run.log))\n- 3.2 s per frame\n")
    problems = check_figures_against_logs(page)
    assert len(problems) == 2 and "['0.48']" in problems[0] and "without a log" in problems[1], problems


RESULTS = REPO / "docs" / "results.md"
CHECKED_RESULTS_SECTIONS = ("Every README figure rerun, ICP timed like the refiner",
                            "Second-order steps at full size, the schedule's candidates, a batch at the defaults")
"""Sections of docs/results.md written since the logs carry their provenance: checked number by number."""


def unlogged_numbers(page, heading: str) -> list[str]:
    """The numbers of section ``heading`` of ``page`` that none of the files the section links holds (code spans,
    commit hashes and quoted earlier claims left out)."""
    text = page.read_text()
    start = text.index(f"## {heading}\n")
    end = text.find("\n## ", start + 3)
    section = text[start:end if end >= 0 else None]
    files = [p for p in linked_files(page, section) if p.exists()]
    logged = set(NUMBER.findall(" ".join(p.read_text() for p in files)))
    prose = LINK.sub(lambda m: m.group(1) if re.match(r"[a-z]+:", m.group(2)) else "", section)
    prose = re.sub(r"`[^`]*`|\"[^\"]*\"", "", prose)
    prose = re.sub(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*\d)[0-9a-f]{7,12}\b", "", prose)
    return sorted({n for n in NUMBER.findall(prose) if n not in logged}, key=float)


@pytest.mark.parametrize("heading", CHECKED_RESULTS_SECTIONS)
def test_results_sections_quote_only_what_their_logs_hold(heading):
    assert unlogged_numbers(RESULTS, heading) == []
