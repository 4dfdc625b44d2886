"""The documentation site: the generated reference pages cover the code they are generated from, the hand-written
exit-code page matches :data:`btfbench.cli.EXIT_CODES`, and the site builds strict (``mkdocs build --strict``)."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from btfbench.cli import COMMANDS, EXIT_CODES, build_parser
from btfbench.cli.reference_pages import PAGES, cli_page, config_page, model_options_page, write_pages
from btfbench.experiments.config_schema import MATERIAL_KEYS, SECTIONS

ROOT = Path(__file__).resolve().parent.parent


def test_cli_page_has_every_command_and_option():
    page = cli_page()
    parser = build_parser(*COMMANDS)
    subs = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices
    for name in COMMANDS:
        assert f"\n## {name}\n" in page, name
        for action in subs[name]._actions:
            for flag in action.option_strings:
                if flag not in ("-h", "--help", "--debug"):
                    assert f"`{flag}`" in page, (name, flag)


def test_cli_page_follows_the_parser(monkeypatch):
    """A new option in a subcommand's parser shows up in the page without touching the generator."""
    from btfbench.cli import info

    original = info.add_arguments

    def with_extra(p):
        original(p)
        p.add_argument("--planted-option", type=int, default=7, help="an option only this test adds")

    monkeypatch.setattr(info, "add_arguments", with_extra)
    row = next(line for line in cli_page().splitlines() if line.startswith("| `--planted-option`"))
    assert "`7`" in row and "an option only this test adds" in row


def test_config_page_has_every_section_and_key():
    page = config_page()
    for section, table in SECTIONS.items():
        assert f"## `[{section}]`" in page
        for key in table or {}:
            assert f"| `{key}` |" in page, (section, key)
    for key in MATERIAL_KEYS:
        assert f"| `{key}` |" in page, key
    assert "one of `auto`, `jaxopt`, `optimistix`, `batched`" in page  # [fit] solver's choices


def test_model_options_page_has_every_option():
    from btfbench.models.spec import builtin_specs

    page = model_options_page()
    for model_id, spec in builtin_specs().items():
        section = page.split(f"\n## `{model_id}`\n")[1].split("\n## ")[0]
        for option in spec.options:
            assert f"| `{option.name}`" in section, (model_id, option.name)
        assert spec.citation in section


def test_write_pages(tmp_path):
    written = write_pages(tmp_path)
    assert sorted(p.relative_to(tmp_path).as_posix() for p in written) == sorted(PAGES)
    assert all(p.read_text().startswith("# ") for p in written)


def test_generated_pages_are_not_committed():
    """The hook refuses a committed copy (it would shadow the generated page)."""
    for rel in PAGES:
        assert not (ROOT / "docs" / rel).exists(), rel


def test_exit_code_page_lists_every_code():
    page = (ROOT / "docs" / "reference" / "exit-codes.md").read_text()
    listed = {int(c) for c in re.findall(r"^\| (\d+) \|", page, flags=re.M)}
    assert listed == set(EXIT_CODES.values())


@pytest.mark.skipif(shutil.which("mkdocs") is None, reason="mkdocs is not installed (pip install -e '.[docs]')")
def test_site_builds_strict(tmp_path):
    run = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-4000:]
    assert (tmp_path / "site" / "reference" / "cli" / "index.html").exists()
    assert (tmp_path / "site" / "reference" / "api" / "index.html").exists()


def _readme() -> str:
    return (ROOT / "README.md").read_text()


def test_readme_first_screen_is_setup_main_job_and_tests():
    """The first code block of the README holds exactly the setup, the main job and the test command."""
    text = _readme()
    first = re.search(r"```bash\n(.*?)```", text, flags=re.S)
    assert first and text.index(first.group(0)) < 1500, "the commands must be on the first screen"
    commands = [line.split("#")[0].strip() for line in first.group(1).splitlines() if line.strip()]
    assert commands == ['python -m pip install -e ".[test]"', "btfbench run quick", "python -m pytest"]
    assert "python -m pytest -m slow" in first.group(1)


def test_readme_is_a_short_guide():
    assert len(_readme().splitlines()) <= 160


def test_readme_links_point_at_files():
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", _readme())
    relative = [link for link in links if "://" not in link]
    assert relative
    missing = [link for link in relative if not (ROOT / link).exists()]
    assert not missing, missing


def test_pages_as_a_module(tmp_path):
    run = subprocess.run([sys.executable, "-m", "btfbench.cli.reference_pages", str(tmp_path)], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "reference" / "cli.md").read_text().startswith("# Command line")
