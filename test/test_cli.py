"""The flat-ros dispatcher: a sub-command imports only its own module (torch and rclpy take seconds to import, and
`flat-ros simulate` needs neither), while `--help` and unknown commands still see every command."""
from __future__ import annotations

import subprocess
import sys

import pytest

PROBE = """
import sys
from flat_ros.cli import build_parser
parser = build_parser({argv!r})
print(sorted(parser._subparsers._group_actions[0].choices), 'torch' in sys.modules, 'rclpy' in sys.modules)
"""


def _probe(argv: list[str]) -> str:
    done = subprocess.run([sys.executable, "-c", PROBE.format(argv=argv)], capture_output=True, text=True,
                          timeout=120, check=True)
    return done.stdout.strip()


def test_a_named_command_imports_only_its_module():
    assert _probe(["simulate", "--help"]) == "['simulate'] False False"


HEAVY_PROBE = """
import sys
from flat_ros.cli import build_parser
build_parser({argv!r})
print(sorted(name for name in ('matplotlib', 'open3d', 'rclpy', 'rosbags', 'torch') if name in sys.modules))
"""


@pytest.mark.parametrize("command", ["bag-eval", "bag-play", "benchmark", "demo", "loop-check", "register", "train"])
def test_a_command_parser_starts_without_the_heavy_libraries(command):
    # These commands import torch, open3d, rosbags, matplotlib and rclpy where they run, not to declare options.
    done = subprocess.run([sys.executable, "-c", HEAVY_PROBE.format(argv=[command, "--help"])], capture_output=True,
                          text=True, timeout=120, check=True)
    assert done.stdout.strip() == "[]"


@pytest.mark.parametrize("argv", [["--help"], ["no-such-command"], []])
def test_help_and_unknown_commands_list_every_command(argv):
    choices = _probe(argv)
    for name in ("bag-eval", "bag-play", "benchmark", "demo", "loop-check", "make-bag", "register", "simulate",
                 "train"):
        assert f"'{name}'" in choices


def test_unknown_command_is_an_argparse_error_listing_the_commands():
    done = subprocess.run([sys.executable, "-m", "flat_ros.cli", "no-such-command"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2
    assert "invalid choice: 'no-such-command'" in done.stderr and "'register'" in done.stderr


def test_preset_errors_name_the_file_the_line_and_the_known_presets(tmp_path):
    from flat_ros.config import load_config
    (tmp_path / "broken.yaml").write_text("preprocessing: [1,\n")
    with pytest.raises(ValueError, match=r"broken.yaml: not valid YAML \(line 2, column 1\)"):
        load_config(str(tmp_path / "broken.yaml"))
    with pytest.raises(FileNotFoundError, match=r"presets: indoor, indoor_paper, outdoor, outdoor_paper;") as missing:
        load_config("indor")
    assert "indor.yaml.yaml" not in str(missing.value) and "train_" not in str(missing.value)
    with pytest.raises(FileNotFoundError, match="preset file .*nope.yaml not found"):
        load_config(str(tmp_path / "nope.yaml"))
    (tmp_path / "cloud.npy").write_bytes(b"")
    with pytest.raises(ValueError, match="is not a .yaml or .yml file"):
        load_config(str(tmp_path / "cloud.npy"))
