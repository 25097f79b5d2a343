"""The command line: exit codes, error lines, files produced, docs that agree."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from stabcli import __version__
from stabcli.cli import cli
from stabcli.io.records import PARAMS_COLUMNS, PARAMS_HEADER

ROOT = Path(__file__).resolve().parents[1]


def invoke(*args: str) -> click.testing.Result:
    return CliRunner().invoke(cli, list(args), catch_exceptions=False)


def test_version_and_help() -> None:
    r = invoke("--version")
    assert r.exit_code == 0 and __version__ in r.output
    for cmd in ("stabilize", "synth"):
        r = invoke(cmd, "--help")
        assert r.exit_code == 0 and "Usage:" in r.output


def test_every_option_has_help_text() -> None:
    for name, cmd in cli.commands.items():  # type: ignore[attr-defined]
        for p in cmd.params:
            if isinstance(p, click.Option):
                assert p.help, f"{name} {p.opts} has no help"


def test_stabilize_writes_all_outputs(tiny_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    r = invoke("stabilize", str(tiny_flight / "flight.mp4"), "--controls", str(tiny_flight / "controls.csv"),
               "-o", str(out))
    assert r.exit_code == 0, r.output
    names = sorted(p.name for p in out.iterdir())
    assert names == ["flight.params.csv", "flight.side_by_side.mp4", "flight.stabilized.mp4", "flight.summary.json"]
    assert (out / "flight.params.csv").read_text().splitlines()[0] == ",".join(PARAMS_HEADER + ["controls_offset_s", "offset_method"])
    summary = json.loads((out / "flight.summary.json").read_text())
    assert summary["settings"]["stabilizer"]["estimation"]["features"] == "klt"
    assert summary["controls"]["source"].endswith("controls.csv")


def test_same_input_twice_gives_identical_csv(tiny_flight: Path, tmp_path: Path) -> None:
    for d in ("a", "b"):
        r = invoke("stabilize", str(tiny_flight / "flight.mp4"), "--controls", str(tiny_flight / "controls.csv"),
                   "-o", str(tmp_path / d), "-q", "--no-side-by-side")
        assert r.exit_code == 0
    assert (tmp_path / "a" / "flight.params.csv").read_bytes() == (tmp_path / "b" / "flight.params.csv").read_bytes()


def test_missing_input_is_a_usage_error(tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["stabilize", str(tmp_path / "nope.mp4")])
    assert r.exit_code == 2 and "does not exist" in r.output


def test_directory_as_video_is_a_usage_error(tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["stabilize", str(tmp_path)])
    assert r.exit_code == 2 and "is a directory" in r.output


def test_not_a_video_is_one_clear_line(tmp_path: Path) -> None:
    bad = tmp_path / "notes.mp4"
    bad.write_text("hello\n" * 100)
    r = CliRunner().invoke(cli, ["stabilize", str(bad), "-o", str(tmp_path / "o")])
    assert r.exit_code == 1
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"Error: {bad}: not a readable video")
    assert not (tmp_path / "o").exists() or list((tmp_path / "o").iterdir()) == []


def test_bad_controls_names_file_and_line(tiny_flight: Path, tmp_path: Path) -> None:
    bad = tmp_path / "c.csv"
    bad.write_text("time,roll,pitch,yaw,altitude\n0,0,0,0,0\n0.1,0,abc,0,0\n")
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "--controls", str(bad),
                                 "-o", str(tmp_path / "o")])
    assert r.exit_code == 1
    assert f"{bad} line 3: column 'pitch' is not a number: 'abc'" in r.output
    assert not (tmp_path / "o").exists() or list((tmp_path / "o").iterdir()) == []


def test_bad_model_is_a_clear_error(tiny_flight: Path, tmp_path: Path) -> None:
    model = tmp_path / "m.json"
    model.write_text('{"format": "stabcli-model", "version": 99, "channels": {}}')
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "--controls",
                                 str(tiny_flight / "controls.csv"), "--model", str(model), "-o", str(tmp_path / "o")])
    assert r.exit_code == 1 and "unsupported model version 99" in r.output


def test_output_folder_that_is_a_file(tiny_flight: Path, tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "-o", str(f)])
    assert r.exit_code == 2  # click: the -o path must be a folder


def test_controls_outside_log_warns_and_counts(tiny_flight: Path, tmp_path: Path) -> None:
    short = tmp_path / "short.csv"
    short.write_text("time,roll,pitch,yaw,altitude\n0,0,0,0,0\n0.5,0.2,0,0,0\n")
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "--controls", str(short),
                                 "-o", str(tmp_path / "o"), "--no-side-by-side"])
    assert r.exit_code == 0
    summary = json.loads((tmp_path / "o" / "flight.summary.json").read_text())
    n = summary["frames"]["commands_outside_log"]
    assert n > 0 and f"warning: {n} frames outside the control log" in r.output


def test_controls_offset_shifts_commands(tiny_flight: Path, tmp_path: Path) -> None:
    r = invoke("stabilize", str(tiny_flight / "flight.mp4"), "--controls", str(tiny_flight / "controls.csv"),
               "--controls-offset", "0.5", "-o", str(tmp_path), "-q", "--no-side-by-side")
    assert r.exit_code == 0
    rows = (tmp_path / "flight.params.csv").read_text().splitlines()[1:]
    in_log = [int(row.split(",")[PARAMS_HEADER.index("cmd_in_log")]) for row in rows]
    times = [float(row.split(",")[1]) for row in rows]
    assert all(v == 0 for v, t in zip(in_log, times) if t < 0.49)
    assert all(v == 1 for v, t in zip(in_log, times) if 0.51 < t < 1.2)


def _options() -> set[str]:
    out = set()
    for cmd in cli.commands.values():  # type: ignore[attr-defined]
        for p in cmd.params:
            if isinstance(p, click.Option):
                out.update(o for o in p.opts + p.secondary_opts if o.startswith("--"))
    return out - {"--help"}


def test_man_page_is_generated_from_the_cli() -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_manpage", ROOT / "man" / "make_manpage.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    render_man_page = module.render_man_page

    assert (ROOT / "man" / "stabcli.1").read_text() == render_man_page(), (
        "man/stabcli.1 is stale: run python man/make_manpage.py > man/stabcli.1")


def test_man_page_and_cli_reference_list_every_option() -> None:
    man = (ROOT / "man" / "stabcli.1").read_text().replace("\\-", "-")
    reference = (ROOT / "docs" / "cli.md").read_text()
    for opt in sorted(_options()):
        assert re.search(re.escape(opt) + r"\b", man), f"{opt} missing from man/stabcli.1"
        assert re.search(re.escape(opt) + r"\b", reference), f"{opt} missing from docs/cli.md"


def test_the_guide_documents_every_params_column() -> None:
    guide = (ROOT / "docs" / "guide.md").read_text()
    for col in PARAMS_COLUMNS:
        assert f"`{col.name}`" in guide, f"column {col.name} not documented in docs/guide.md"


def test_the_readme_is_short() -> None:
    """The README is for a newcomer: what stabcli is, the quick start, the map; the rest is in docs/."""
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines; at most 250 (move details to docs/)"


def _relative_links(markdown: str) -> list[str]:
    """The targets of inline links ``[text](target)`` outside code, without a URL scheme or a bare ``#anchor``."""
    text = re.sub(r"^```.*?^```", "", markdown, flags=re.S | re.M)  # fenced code blocks
    text = re.sub(r"`[^`\n]*`", "", text)  # inline code
    targets = re.findall(r"\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)", text)
    return [t for t in targets if not re.match(r"[A-Za-z][A-Za-z0-9+.-]*:", t) and not t.startswith("#")]


def test_relative_links_in_the_documents_point_to_existing_files() -> None:
    documents = [ROOT / "README.md", ROOT / "CONTRIBUTING.md", *sorted((ROOT / "docs").glob("*.md"))]
    broken = []
    for doc in documents:
        for target in _relative_links(doc.read_text()):
            path = target.split("#", 1)[0]
            if not (doc.parent / path).exists():
                broken.append(f"{doc.relative_to(ROOT)}: {target}")
    assert not broken, "links to missing files:\n" + "\n".join(broken)


def test_link_extraction_skips_code_urls_and_anchors() -> None:
    text = "See [the guide](docs/guide.md#inputs), [a site](https://example.org), [here](#top).\n" \
           "```\n[not](a-link.md)\n```\n`[nor](this.md)`\n"
    assert _relative_links(text) == ["docs/guide.md#inputs"]


@pytest.mark.parametrize("cmd", ["stabilize", "synth"])
def test_man_page_lists_commands(cmd: str) -> None:
    assert cmd in (ROOT / "man" / "stabcli.1").read_text()


def test_the_cli_reference_is_current() -> None:
    """docs/cli.md is generated from --help: stale, it fails here (regenerate it, as the message says)."""
    spec = importlib.util.spec_from_file_location("make_cli_md", ROOT / "docs" / "make_cli_md.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert (ROOT / "docs" / "cli.md").read_text() == module.render_cli_md(), (
        "docs/cli.md is stale: run python docs/make_cli_md.py > docs/cli.md")


def test_a_stale_cli_reference_is_found(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The check above can fail: a help text changed after the page was written."""
    spec = importlib.util.spec_from_file_location("make_cli_md", ROOT / "docs" / "make_cli_md.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    before = module.render_cli_md()
    synth = module.cli.commands["synth"]
    monkeypatch.setattr(synth, "help", (synth.help or "") + " Changed.")
    assert module.render_cli_md() != before
