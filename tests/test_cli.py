"""The console script: every subcommand is listed and reachable."""

import subprocess
import sys

from polar6d.cli import SUBCOMMANDS, main


def test_help_lists_every_subcommand():
    out = subprocess.run(
        [sys.executable, "-m", "polar6d", "--help"], capture_output=True, text=True, check=True
    )
    for name in ["generate", "preview", "ingest", "pretrain", "finetune", "evaluate", "predict", "demo"]:
        assert name in SUBCOMMANDS
        assert f"    {name}" in out.stdout


def test_unknown_subcommand_fails(capsys):
    try:
        code = main(["no-such-command"])
    except SystemExit as e:  # argparse exits with 2 on an invalid choice
        code = e.code
    assert code == 2
