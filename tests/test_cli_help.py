"""`risnoma <command> --help` says each default once: where a flag's default is worked out at run
time (from --config, the checkpoint, the run name...), its help says so in words in place of
tyro's "(default: None)" or "(default: '')", and the text before it names no default of its own."""

from __future__ import annotations

import re

import pytest

from risnoma.deploy import cli

# Every command whose flags tyro parses (`actors` is argparse; `room`, `secure` dispatch further).
COMMANDS = [
    ["run"], ["room", "rates"], ["room", "map"], ["room", "demo"], ["train"], ["evaluate"], ["up"], ["status"],
    ["reproduce"], ["router"], ["actor"], ["replay"], ["learner"], ["predictor"], ["predictor", "report"],
    ["record"], ["inspect"], ["play"], ["secure", "init"],
]  # fmt: skip
# A default said in words in the help text itself (tyro adds its own "(default: ...)" after it).
IN_WORDS = re.compile(r"\(default\b|\bdefault:|; default\b|\bempty: |\b[Nn]one: ")


def _help(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        cli.main([*argv, "--help"])
    assert exc.value.code == 0
    return capsys.readouterr().out


def _options(text: str) -> list[str]:
    """Each option's whole entry (flag, help, hint) with its wrapped lines joined, from tyro's help as
    printed off a terminal (no box characters: "  --flag META  text", continuations indented deeper)."""
    entries: list[str] = []
    for line in text.splitlines():
        body = line.strip(" │")
        if not body or set(body) <= set("-─╭╮╰╯"):
            continue
        indent = len(line) - len(line.lstrip(" │"))
        if indent <= 3 and (body.startswith("-") or re.match(r"[A-Z][A-Z_]*\b", body)):
            entries.append(body)
        elif indent > 3 and entries:
            entries[-1] += " " + body
    return [re.sub(r"\s+", " ", e) for e in entries]


@pytest.mark.parametrize("argv", COMMANDS, ids=" ".join)
def test_each_default_is_said_once(
    argv: list[str], capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("COLUMNS", "100")  # one column of options
    options = _options(_help(argv, capsys))
    assert options, "no options parsed from the help"
    for entry in options:
        text, _, hint = entry.rpartition("(default")
        assert not IN_WORDS.search(text if hint else entry), entry


def test_up_says_the_computed_defaults_in_words(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("COLUMNS", "100")
    options = {e.split()[0]: e for e in _options(_help(["up"], capsys))}
    assert options["--router-host"].endswith("(default: 127.0.0.1; with --ray, this node's address in the cluster)")
    assert options["--run"].endswith("(default: up-<date>-<time>)")
    assert options["--out"].endswith("(default: runs/<run name>)")


def test_help_points_to_measurements_instead_of_quoting_them(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("COLUMNS", "100")
    greedy = next(e for e in _options(_help(["train"], capsys)) if e.startswith("--greedy-net"))
    assert "bench/results/greedy_net.txt" in greedy and "measured" not in greedy
    idle = next(e for e in _options(_help(["up"], capsys)) if e.startswith("--actor-idle"))
    assert "updates/s" not in idle
