"""The launch file names things that exist, and the plain command line really starts and stops the node."""
from __future__ import annotations

import ast
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ET
from importlib import import_module
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / "launch_scripts" / "flat_registration.launch.py"
RUN_NODE = REPO / "launch_scripts" / "run_node.sh"


def string_constants(tree: ast.AST) -> set[str]:
    return {node.value for node in ast.walk(tree) if isinstance(node, ast.Constant) and isinstance(node.value, str)}


def console_scripts() -> dict[str, str]:
    """``name -> module:function`` of setup.py's console_scripts, read without running setup.py."""
    tree = ast.parse((REPO / "setup.py").read_text())
    scripts = {}
    for text in string_constants(tree):
        if "=" in text and ":" in text:
            name, target = (part.strip() for part in text.split("=", 1))
            scripts[name] = target
    return scripts


def keyword_values(tree: ast.AST, call: str) -> dict[str, ast.AST]:
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == call:
            return {kw.arg: kw.value for kw in node.keywords}
    raise AssertionError(f"no {call}(...) call")


def test_launch_file_parses_and_names_existing_things() -> None:
    tree = ast.parse(LAUNCH.read_text(), filename=str(LAUNCH))
    functions = {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}
    assert "generate_launch_description" in functions
    node_args = keyword_values(tree, "Node")
    package = ast.literal_eval(node_args["package"])
    executable = ast.literal_eval(node_args["executable"])
    assert package == ET.parse(REPO / "package.xml").getroot().findtext("name")
    module, function = console_scripts()[executable].split(":")
    assert callable(getattr(import_module(module), function))
    constants = string_constants(tree)
    # The default parameter file: share/flat_ros/<config>/<file>, installed from the repository's config/.
    assert (REPO / "config" / "flat_node.yaml").is_file() and {"config", "flat_node.yaml"} <= constants
    assert "config/*.yaml" in (REPO / "setup.py").read_text()
    declared = {ast.literal_eval(node.args[0]) for node in ast.walk(tree)
                if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "DeclareLaunchArgument"}
    assert {"params_file", "namespace", "use_sim_time", "source_topic", "target_topic"} <= declared
    used = {ast.literal_eval(node.args[0]) for node in ast.walk(tree)
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "LaunchConfiguration"}
    assert used == declared
    remapped = {ast.literal_eval(pair.elts[0]) for pair in node_args["remappings"].elts}
    assert remapped == {"~/source", "~/target"}


def test_run_node_script_is_valid_bash_and_names_existing_files() -> None:
    assert os.access(RUN_NODE, os.X_OK)
    subprocess.run(["bash", "-n", str(RUN_NODE)], check=True)
    text = RUN_NODE.read_text()
    assert "config/flat_node.yaml" in text and "flat_registration_node" in console_scripts()
    assert "--params-file" in text and "~/source:=" in text


def test_help_prints_usage_without_starting_the_node() -> None:
    from flat_ros.ros.node_main import USAGE
    node = subprocess.run([sys.executable, "-m", "flat_ros.ros.node_main", "--help"], capture_output=True, text=True,
                          timeout=60, check=False)
    assert node.returncode == 0 and node.stdout.strip() == USAGE.strip() and "rcl" not in node.stderr
    script = subprocess.run(["bash", str(RUN_NODE), "-h"], capture_output=True, text=True, timeout=60, check=False)
    assert script.returncode == 0 and script.stdout.startswith("Run flat_registration_node without `launch`")
    assert "set -euo" not in script.stdout


def read_lines(stream, lines: "queue.Queue[str]") -> None:
    for line in stream:
        lines.put(line)


@pytest.mark.ros
def test_run_node_starts_the_node_and_sigint_stops_it_cleanly() -> None:
    exe = Path(sys.executable).parent / "flat_registration_node"
    if not exe.is_file():
        pytest.skip("the package is not installed in this environment (no flat_registration_node script)")
    env = {**os.environ, "FLAT_NODE_EXE": str(exe), "ROS_DOMAIN_ID": str(100 + os.getpid() % 100)}
    process = subprocess.Popen([str(RUN_NODE), "--source", "/velodyne_points", "--namespace", "/robot",
                                "--sim-time", "-p", "method:=fpfh_ransac"], stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True)
    lines: "queue.Queue[str]" = queue.Queue()
    threading.Thread(target=read_lines, args=(process.stdout, lines), daemon=True).start()
    seen: list[str] = []
    deadline = time.monotonic() + 90.0
    try:
        while not any("publishing /diagnostics" in line for line in seen):
            assert process.poll() is None, "".join(seen)
            assert time.monotonic() < deadline, "the node did not start in 90 s:\n" + "".join(seen)
            try:
                seen.append(lines.get(timeout=1.0))
            except queue.Empty:
                pass
        process.send_signal(signal.SIGINT)
        returncode = process.wait(timeout=30)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    time.sleep(0.2)
    while not lines.empty():
        seen.append(lines.get())
    text = "".join(seen)
    assert returncode == 0, text
    assert "subscribing /velodyne_points requesting QoS reliability=best_effort" in text
    assert "[robot.flat_registration_node]" in text and "use_sim_time=True" in text
