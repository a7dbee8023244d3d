"""README promises: it stays short, its Quickstart commands are the ones CI runs, its Python example needs one import,
its links (and those of docs/) lead somewhere, and the generated CLI reference (docs/cli.md) matches --help."""

import re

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
