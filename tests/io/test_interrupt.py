"""Ctrl-C under the CLI's SIGINT handler: an interrupt swallowed on the way (as ctypes drops one raised inside
llvmlite's callback while numba compiles) still stops the publish of a run's outputs."""

import signal

import click
import pytest
from click.testing import CliRunner

from poserefine import interrupt
from poserefine.cli.common import handle_errors
from poserefine.io.files import atomic_write_text, staged_outputs


@pytest.fixture(autouse=True)
def sigint_not_ignored():
    """Python's own SIGINT handler, as in a terminal: a test run started in the background of a non-interactive
    shell inherits SIGINT ignored, and the CLI's handler (rightly) leaves an ignored SIGINT alone."""
    before = signal.getsignal(signal.SIGINT)
    if before == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


def swallowed_ctrl_c() -> None:
    """Deliver SIGINT to this process and drop the KeyboardInterrupt, as a native callback would."""
    try:
        signal.raise_signal(signal.SIGINT)
    except KeyboardInterrupt:
        pass


def test_a_swallowed_interrupt_stops_the_staged_publish(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "refined.json").write_text("earlier\n")
    before = signal.getsignal(signal.SIGINT)
    with interrupt.handling_sigint():
        with pytest.raises(KeyboardInterrupt):
            with staged_outputs(out) as stage:
                (stage / "refined.json").write_text("new\n")
                (stage / "refined.csv").write_text("new\n")
                swallowed_ctrl_c()
        assert interrupt.requested()
        with pytest.raises(KeyboardInterrupt):  # and so does every later atomic write
            atomic_write_text(out / "summary.txt", "new\n")
    assert (out / "refined.json").read_text() == "earlier\n"
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["out", "refined.json"]  # no staging folder left
    assert not interrupt.requested()  # cleared, and the previous handler back
    assert signal.getsignal(signal.SIGINT) is before


def test_library_use_without_the_handler_is_unchanged(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        signal.raise_signal(signal.SIGINT)  # Python's own handler: no flag
    assert not interrupt.requested()
    with staged_outputs(tmp_path / "out") as stage:
        (stage / "a.txt").write_text("a\n")
    assert (tmp_path / "out" / "a.txt").read_text() == "a\n"


@click.command()
@click.argument("path")
@handle_errors
def _writes_after_a_swallowed_ctrl_c(path):
    swallowed_ctrl_c()
    atomic_write_text(path, "new\n")


@click.command()
@handle_errors
def _swallows_ctrl_c_at_its_end():
    swallowed_ctrl_c()


@click.command()
@handle_errors
def _fails_after_a_swallowed_ctrl_c():
    swallowed_ctrl_c()
    raise RuntimeError("no compiled object yet")  # what numba raises when its compile lost the interrupt


@pytest.mark.parametrize("command, args", [(_writes_after_a_swallowed_ctrl_c, ["PATH"]),
                                           (_swallows_ctrl_c_at_its_end, []), (_fails_after_a_swallowed_ctrl_c, [])])
def test_a_command_exits_130_after_a_swallowed_ctrl_c(tmp_path, command, args):
    path = tmp_path / "refined.json"
    path.write_text("earlier\n")
    res = CliRunner().invoke(command, [str(path) if a == "PATH" else a for a in args])
    assert res.exit_code == 130, res.output
    assert res.output.strip().endswith("interrupted")
    assert path.read_text() == "earlier\n"
    assert not interrupt.requested()
