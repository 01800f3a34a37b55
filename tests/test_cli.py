import subprocess
import sys


def run_irhs(*args):
    return subprocess.run([sys.executable, "-m", "host.cli", *args], capture_output=True, text=True)


def test_help_lists_subcommands():
    r = run_irhs("--help")
    assert r.returncode == 0
    assert "version" in r.stdout


def test_unknown_subcommand_is_usage_error():
    r = run_irhs("no-such-command")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert "invalid choice" in r.stderr


def test_no_subcommand_exits_2():
    assert run_irhs().returncode == 2


def test_version_prints():
    r = run_irhs("version")
    assert r.returncode == 0 and r.stdout.strip()
