"""The CLI frame: subcommands, --version, --set typing, config errors before any work."""

from __future__ import annotations

import subprocess
import sys

import yaml
from click.testing import CliRunner

from facesynth import __version__
from facesynth.cli import main

COMMANDS = ["bake", "landmarks", "render", "train-features", "evaluate"]


def test_help_lists_subcommands_and_version():
    r = CliRunner().invoke(main, ["--help"])
    assert r.exit_code == 0
    for c in COMMANDS + ["demo"]:
        assert c in r.output
    r = CliRunner().invoke(main, ["--version"])
    assert r.exit_code == 0 and __version__ in r.output


def test_every_subcommand_help_describes_real_options():
    for c in COMMANDS:
        r = CliRunner().invoke(main, [c, "--help"])
        assert r.exit_code == 0, r.output
        assert "Unavailable" not in r.output, r.output
        assert "--config" in r.output and "--set" in r.output and "--out" in r.output
        assert "Config keys" in r.output


def test_unknown_key_rejected_before_work(tmp_path):
    out = tmp_path / "o"
    r = CliRunner().invoke(main, ["bake", "--out", str(out), "--set", "bake.nope=1"])
    assert r.exit_code == 2
    assert "unknown key bake.nope" in r.output
    assert not out.exists()


def test_bad_type_in_file_names_file_and_key(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("run:\n  workers: many\n")
    r = CliRunner().invoke(main, ["landmarks", "--config", str(cfg), "--manifest", "m.txt",
                                  "--out", str(tmp_path / "o")])
    assert r.exit_code == 2
    assert "run.workers" in r.output and str(cfg) in r.output and "expected integer" in r.output


def test_resolved_config_written_and_failures_not_fatal(tmp_path):
    m = tmp_path / "m.txt"
    m.write_text("missing/a.jpg\nmissing/b.jpg\n")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "c.jpg").write_bytes(b"")
    m.write_text("missing/a.jpg\nmissing/b.jpg\nempty/c.jpg\n")
    out = tmp_path / "o"
    r = CliRunner().invoke(main, ["landmarks", "--manifest", str(m), "--out", str(out), "--workers", "1",
                                  "--quiet", "--max-failure-rate", "1", "--set", "run.shard_size=2"])
    assert r.exit_code == 0, r.output
    assert "3 failed" in r.output and "missing_file (2)" in r.output and "empty_file (1)" in r.output
    resolved = yaml.safe_load((out / "config.resolved.yaml").read_text())
    assert resolved["run"]["shard_size"] == 2 and resolved["io"]["manifest"] == str(m)


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "facesynth.cli", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and __version__ in r.stdout
