"""Without the viz extra, the commands that write Rerun recordings exit 2 and say how
to install it (this file runs whether or not ``rerun-sdk`` is installed)."""

from __future__ import annotations

import sys

from labelkit.cli import main


def test_view_and_eval_record_exit_2_with_the_install_command(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` raises ImportError
    out = tmp_path / "x.rrd"
    (tmp_path / "in").mkdir()
    assert main(["view", str(tmp_path / "in"), "--out", str(out)]) == 2  # out: not inside
    err = capsys.readouterr().err
    assert "needs the viz extra" in err and "pip install -e '.[viz]'" in err
    assert "Traceback" not in err and not out.exists()
    ev = tmp_path / "ev"
    assert main(["eval", "--record", "--episodes", "1", "--out", str(ev)]) == 2
    assert "pip install -e '.[viz]'" in capsys.readouterr().err
    assert not ev.exists()
    assert main(["eval", "--episodes", "0", "--out", str(ev)]) == 2  # recording off: not asked
    assert "viz extra" not in capsys.readouterr().err
