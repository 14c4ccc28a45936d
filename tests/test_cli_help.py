"""``proin --help`` names every subcommand, Lightning's and the tools, with one line each."""
from __future__ import annotations

import pytest
from lightning.pytorch.cli import LightningCLI

from proin_pyg.cli import TOOLS, main


def test_help_lists_every_subcommand_once(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    lines = capsys.readouterr().out.splitlines()
    commands = [*LightningCLI.subcommands(), *TOOLS]
    assert set(commands) == {"fit", "validate", "test", "predict", "forecast", "plot", "synth",
                             "malloc", "table", "ensemble-heads", "export", "curve"}
    for name in commands:
        rows = [line for line in lines if line.split()[:1] == [name]]
        assert len(rows) == 1, name  # one line, a description after the name
        assert len(rows[0].split()) > 3 and len(rows[0]) <= 100, rows[0]


def test_no_command_is_a_usage_error_with_the_listing(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: proin <command>") and "  synth " in err


def test_a_tool_still_gets_its_own_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["plot", "--help"])
    assert exit_info.value.code == 0
    assert "--ckpt" in capsys.readouterr().out


@pytest.mark.parametrize("subcommand", ["fit", "test", "predict"])
def test_linked_keys_are_shown_in_words(subcommand: str, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 23 item 13: no ``functools.partial(<function ... at 0x...>)`` in the help."""
    with pytest.raises(SystemExit):
        main([subcommand, "--help"])
    out = capsys.readouterr().out
    assert "functools.partial" not in out and " at 0x" not in out
    assert "hist_steps of the data module(data, model.init_args.model) --> " \
           "model.init_args.model.init_args.hist_steps" in out


@pytest.mark.parametrize("args, want", [([], True), (["--test_after_fit", "false"], False),
                                        (["--test_after_fit", "true"], True), (["--no_test_after_fit"], False),
                                        (["--test_after_fit"], True), (["--test_after_fit=no"], False)])
def test_test_after_fit_takes_a_value_or_none(args: list[str], want: bool, tmp_path, monkeypatch) -> None:
    """Issue 23 item 12: ``--test_after_fit false`` is accepted (as ``--no_test_after_fit``)."""
    from lightning.pytorch import LightningDataModule, LightningModule

    from proin_pyg.cli import ProInCLI
    from conftest import REPO

    monkeypatch.chdir(tmp_path)
    cli = ProInCLI(LightningModule, LightningDataModule, subclass_mode_model=True, subclass_mode_data=True,
                   run=False, args=["-c", str(REPO / "conf" / "demo.yaml"), *args], auto_configure_optimizers=False)
    assert cli.config["test_after_fit"] is want
