"""The CLI's progress display: off a terminal it stays quiet (errors stay one line) unless the
wait has nothing else reporting it; on a terminal it draws and leaves stdout alone."""

from __future__ import annotations

import io

from mrm_hil.cli.progress import progress


def test_off_a_terminal_nothing_is_said_unless_asked(capsys):
    with progress("calibrating [x]", total=1.0, done="calibrated") as update:
        update(0.5, "half [way]")
    assert capsys.readouterr().err == ""
    with progress("compiling", done="compiled", say_always=True) as update:
        update(1.0)
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "mrm-hil: compiling" and err[1].startswith("mrm-hil: compiled in ") and len(err) == 2


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_on_a_terminal_text_in_brackets_is_shown_as_written(capsys):
    # rich reads [..] as markup: a profile path or option text in brackets must neither vanish nor raise
    screen = _Terminal()
    with progress("calibrating [/topic.]field[[i]]", total=2.0, done="calibrated", stream=screen) as update:
        update(1.0, "hold [1] of 2")
        update(2.0)
    out = capsys.readouterr()
    assert out.out == ""
    assert "calibrated in " in out.err
    assert "hold [1] of 2" in screen.getvalue() or "[/topic.]field[[i]]" in screen.getvalue()
