"""The user documentation stays true to the code: ``-h`` / ``--version``, an example in every
command's help that the command accepts, docs/cli.md covering every command and option, and a
README that is short, quotes the tested planner loop and keeps the quick-start commands."""

from __future__ import annotations

import re
import shlex
import textwrap
from pathlib import Path

import pytest
import typer

from eval.cli import app, main, version

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
QUICK_START = (
    'python3 -m venv .venv && . .venv/bin/activate && pip install torch==2.13.0 && pip install -e . '
    '&& inhand demo --out inhand-demo',
    'python3 -m venv .venv && . .venv/bin/activate && pip install torch==2.13.0 && pip install -e '
    '".[test,ros,onnx,evo]" && python -m pytest -q -m "not slow"',
)


def registered() -> dict:
    return dict(typer.main.get_command(app).commands)


def example_of(cmd) -> str:
    found = re.search(r"^\s*Example: (inhand .+)$", cmd.help or "", re.MULTILINE)
    return found.group(1) if found else ""


@pytest.mark.parametrize("flag", ["-h", "--help"])
def test_help_flags_exit_0_for_the_root_and_every_command(flag, capsys):
    assert main([flag]) == 0
    assert "Usage" in capsys.readouterr().out
    for name in registered():
        assert main([name, flag]) == 0, name
        assert "Example: inhand" in capsys.readouterr().out, name


def test_version_prints_the_distribution_version(capsys):
    assert main(["--version"]) == 0
    out = capsys.readouterr().out.strip()
    assert out == f"inhand {version()}"
    declared = re.search(r'^version = "([^"]+)"', (ROOT / "pyproject.toml").read_text(), re.M).group(1)
    assert version() == declared


@pytest.mark.parametrize("name", sorted(registered()))
def test_each_help_example_is_accepted_by_its_command(name):
    """The example parses: its options and arguments exist and the required ones are given."""
    cmd = registered()[name]
    example = example_of(cmd)
    assert example, f"{name}: no 'Example: inhand {name} ...' line in its help"
    words = shlex.split(example)
    assert words[:2] == ["inhand", name], example
    cmd.make_context(name, words[2:])  # raises click's UsageError on an unknown or missing option


def test_cli_md_covers_every_command_and_option():
    text = (ROOT / "docs" / "cli.md").read_text()
    for name, cmd in registered().items():
        assert f"## `inhand {name}`" in text, f"docs/cli.md lacks {name}: run python -m docs.gen_cli"
        for param in cmd.params:
            for opt in param.opts:
                if opt.startswith("-"):
                    assert opt in text, f"docs/cli.md lacks {name} {opt}: run python -m docs.gen_cli"


def test_readme_is_short_and_quotes_the_tested_code():
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    for command in QUICK_START:
        assert command in text.splitlines() or f"# {command}" in text, command
    source = (ROOT / "examples" / "planner_loop.py").read_text()
    loop = re.search(r"# --- planner loop \(README\) ---\n(.*?)\n\s*# --- end planner loop ---", source, re.S)
    assert loop, "examples/planner_loop.py lost its README markers"
    assert textwrap.dedent(loop.group(1)).strip() in text, "README's planner loop differs from the example"


@pytest.mark.parametrize("page", ["README.md", "docs/results.md", "docs/cli.md"])
def test_user_pages_have_no_scratch_paths_dates_or_issue_numbers(page):
    text = (ROOT / page).read_text()
    assert "/work/" not in text and "/tmp/" not in text
    assert not re.search(r"\b20\d\d-\d\d-\d\d\b", text)
    assert not re.search(r"\bissue \d+\b", text, re.IGNORECASE)


def test_readme_links_to_files_that_exist():
    """Relative links resolve, except the docs pages written alongside (listed in the README)."""
    text = README.read_text()
    pending = {"docs/architecture.md", "docs/estimators.md", "docs/fusion.md", "docs/guarantees.md",
               "docs/robustness.md", "docs/speed.md", "docs/sim_realism.md"}
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
        if "://" in target or target in pending:
            continue
        assert (ROOT / target).exists(), f"README links to missing {target}"


@pytest.mark.parametrize("page", ["README.md", "docs/cli.md"])
def test_shell_examples_are_accepted_by_the_cli(page):
    """Every ``inhand ...`` line of the page's shell blocks parses (options exist, required ones
    given), so the README and the notes in docs/cli.md cannot drift from the commands."""
    text = (ROOT / page).read_text().replace("\\\n", " ")
    lines = [line.split("  #")[0].strip() for block in re.findall(r"```bash\n(.*?)```", text, re.S)
             for line in block.splitlines()]
    cmds = registered()
    checked = 0
    for line in lines:
        for part in line.split("&&"):
            words = shlex.split(part.strip())
            if len(words) >= 2 and words[0] == "inhand" and words[1] in cmds:
                cmds[words[1]].make_context(words[1], words[2:])
                checked += 1
    assert checked >= 4


@pytest.mark.slow
def test_cli_md_is_what_gen_cli_writes():
    """docs/cli.md is regenerated after a change to a command's options or help."""
    from docs.gen_cli import OUT, render

    assert OUT.read_text() == render(), "docs/cli.md is stale: run python -m docs.gen_cli"


@pytest.mark.parametrize("page", ["README.md", "docs/cli.md"])
def test_mapping_files_shown_are_valid(page, tmp_path):
    """The mapping files the pages show load without error (field names and forms checked)."""
    from eval.importers.mapping import load_mapping

    blocks = re.findall(r"```yaml\n(.*?)```", (ROOT / page).read_text(), re.S)
    assert blocks
    for i, block in enumerate(blocks):
        path = tmp_path / f"mapping{i}.yaml"
        path.write_text(block)
        cfg = load_mapping(path)
        assert cfg.camera_topic and cfg.tactile_topic and cfg.pose_topic
