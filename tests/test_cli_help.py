"""Every subcommand of the four CLIs prints its help (argparse expands % in help strings)."""

import pytest

from benchmarks.cli import main as bench_main
from deploy_pi.cli import main as deploy_main
from identification.cli import main as ident_main
from mpc_throttle.cli import main as model_main

CASES = [(bench_main, c) for c in ("run", "list", "sensitivity", "list-cycles", "plot-cycle")]
CASES += [(deploy_main, c) for c in ("run", "hil", "calibrate", "build", "push", "status")]
CASES += [(ident_main, c) for c in ("fit", "experiment")]
CASES += [(model_main, c) for c in ("demo", "static-map", "params")]


@pytest.mark.parametrize("main,command", CASES, ids=[f"{m.__module__.split('.')[0]}-{c}" for m, c in CASES])
def test_help(main, command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert "usage:" in capsys.readouterr().out
