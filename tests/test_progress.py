"""Progress bars: drawn only on a terminal, never with TQDM_DISABLE or --quiet
(``schemas.progress``), and every long command takes --quiet."""

from __future__ import annotations

import io

import pytest

from labelkit.cli import build_parser, main
from schemas.progress import bars_enabled
from tests.fixtures import tiny_config


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize(
    ("progress", "env", "terminal", "drawn"),
    [
        (True, None, True, True),
        (False, None, True, False),
        (True, None, False, False),  # a log file or a pipe
        (True, "1", True, False),
        (True, "True", True, False),
        (True, "0", True, True),
        (True, "false", True, True),
        (True, "", True, True),
    ],
)
def test_bars_follow_the_terminal_and_tqdm_disable(monkeypatch, progress, env, terminal, drawn):
    if env is None:
        monkeypatch.delenv("TQDM_DISABLE", raising=False)
    else:
        monkeypatch.setenv("TQDM_DISABLE", env)
    stream = _Terminal() if terminal else io.StringIO()
    assert bars_enabled(progress, stream) is drawn


LONG_COMMANDS = ["build", "generate", "annotate", "label", "aggregate", "noise", "cache",
                 "train", "predict", "eval", "study", "view"]  # fmt: skip


@pytest.mark.parametrize("command", LONG_COMMANDS)
def test_every_long_command_takes_quiet(command):
    parser = build_parser(only=command)
    sub = next(a for a in parser._actions if a.dest == "command")
    options = {s for a in sub.choices[command]._actions for s in a.option_strings}
    assert {"--quiet", "-q"} <= options


def test_quiet_build_draws_no_bar_even_on_a_terminal(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TQDM_DISABLE", "")  # restored after the test (main sets it)
    monkeypatch.setattr("sys.stderr", _Terminal())
    cfg = tiny_config(tmp_path, easy=1, moderate=0)
    assert main(["build", str(cfg), "--out", str(tmp_path / "o"), "--workers", "1",
                 "--stages", "generate", "--quiet"]) == 0  # fmt: skip
    import sys

    assert "sample/s" not in sys.stderr.getvalue() and "%|" not in sys.stderr.getvalue()
    assert "build summary" in capsys.readouterr().out
