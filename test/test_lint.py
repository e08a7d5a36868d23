"""Repository hygiene: the package passes flake8, and its core (everything outside ``flat_ros.ros``) imports without
rclpy, so that training, evaluation and the CLI run on machines without ROS."""
from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MAX_LINE_LENGTH = 120

#: Run in a fresh interpreter: make every import of rclpy fail, import each core module, and print the count.
IMPORT_CORE_WITHOUT_RCLPY = textwrap.dedent("""
    import importlib
    import importlib.abc
    import pkgutil
    import sys


    class BlockRclpy(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "rclpy" or name.startswith("rclpy."):
                raise ImportError(f"{name} is blocked: the core must import without rclpy")
            return None


    sys.meta_path.insert(0, BlockRclpy())
    try:
        import rclpy  # noqa: F401
    except ImportError:
        pass
    else:
        raise SystemExit("the rclpy blocker does not work")

    import flat_ros

    failures = []

    def note(name):
        failures.append(f"{name}: {sys.exc_info()[1]!r}")

    names = sorted(info.name for info in pkgutil.walk_packages(flat_ros.__path__, "flat_ros.", onerror=note)
                   if info.name != "flat_ros.ros" and not info.name.startswith("flat_ros.ros."))
    for name in names:
        try:
            importlib.import_module(name)
        except Exception as error:
            failures.append(f"{name}: {error!r}")
    if failures:
        raise SystemExit("core modules that need rclpy:\\n" + "\\n".join(failures))
    assert not any(module == "rclpy" or module.startswith("rclpy.") for module in sys.modules)
    print(len(names))
""")


def test_flake8_finds_nothing_in_the_package() -> None:
    pytest.importorskip("flake8")
    run = subprocess.run([sys.executable, "-m", "flake8", f"--max-line-length={MAX_LINE_LENGTH}", "flat_ros"],
                         cwd=REPO, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and not run.stdout.strip(), f"flake8 findings:\n{run.stdout}{run.stderr}"


def test_core_modules_import_without_rclpy() -> None:
    run = subprocess.run([sys.executable, "-c", IMPORT_CORE_WITHOUT_RCLPY], cwd=REPO, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, f"{run.stdout}\n{run.stderr}"
    imported = int(run.stdout.strip().splitlines()[-1])
    # flat_ros has well over 50 core modules; a walk that found few of them would prove nothing.
    assert imported > 50, f"only {imported} core modules were found"


@pytest.mark.parametrize("script", sorted(str(p.relative_to(REPO)) for p in REPO.glob("tools/*.sh"))
                         + sorted(str(p.relative_to(REPO)) for p in REPO.glob("launch_scripts/*.sh")))
def test_shell_scripts_parse(script: str) -> None:
    run = subprocess.run(["bash", "-n", script], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr


@pytest.mark.parametrize("script", ["tools/evaluate_weights.sh", "tools/select_checkpoint.sh"])
def test_weight_tools_refuse_an_unknown_preset(script: str, tmp_path: Path) -> None:
    run = subprocess.run(["bash", script, "underwater", str(tmp_path)], cwd=REPO, capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 2 and "preset must be indoor or outdoor, got 'underwater'" in run.stderr
