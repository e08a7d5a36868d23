"""Fast DDS settings of the node's entry point: the shipped profile for real-size clouds, and what the kernel caps.

A best-effort cloud of a real LiDAR (1-13 MB) published by another process on the same host travels by default
through the publisher's 512 KiB shared-memory segment; a cloud that does not fit while the reader catches up is
lost whole, and a reader cannot enlarge another process's segment. ``config/fastdds.xml`` therefore leaves shared
memory out (publishers then send over UDP) and asks for a UDP receive buffer of :data:`RECEIVE_BUFFER_BYTES`, which
the kernel caps at ``net.core.rmem_max``: raising that needs root, so it is detected and named in a warning.
``docs/dds.md`` has the measurements. The profile is applied only when the user has not chosen one.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, MutableMapping

from flat_ros.config import config_dirs

#: Environment variables through which Fast DDS 2 (FASTRTPS_) and 3 (FASTDDS_) load a profile file.
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
#: Profile files Fast DDS loads by itself from the working directory.
WORKING_DIRECTORY_PROFILES = ("DEFAULT_FASTRTPS_PROFILES.xml", "DEFAULT_FASTDDS_PROFILES.xml")
FAST_DDS_RMWS = ("rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp")
SHIPPED_PROFILE = "fastdds.xml"
#: The same profile with LOCALHOST discovery, for ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (see that file).
LOCALHOST_PROFILE = "fastdds_localhost.xml"
#: The UDP receive buffer both profiles ask for (their ``receiveBufferSize``): several 12 MB clouds.
RECEIVE_BUFFER_BYTES = 33_554_432
RMEM_MAX_PATH = Path("/proc/sys/net/core/rmem_max")


@dataclass(frozen=True)
class DdsSetup:
    """What the entry point did to the middleware settings, and what to tell the user about them."""

    profile: Path | None
    notes: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()

    def log(self, info: Callable[[str], None], warning: Callable[[str], None]) -> None:
        """Write the notes and warnings to a logger's ``info`` and ``warning``."""
        for line in self.notes:
            info(line)
        for line in self.warnings:
            warning(line)


def find_profile(name: str) -> Path:
    """The shipped profile file ``name`` (source checkout, colcon or pip install); FileNotFoundError if absent."""
    for directory in config_dirs():
        if (directory / name).is_file():
            return directory / name
    raise FileNotFoundError(f"Fast DDS profile {name} not found in {', '.join(map(str, config_dirs()))}")


def user_profile(environ: MutableMapping[str, str], cwd: Path) -> str | None:
    """How the user chose a Fast DDS profile (a variable, even empty, or a default file in ``cwd``), or None."""
    for variable in PROFILE_VARIABLES:
        if variable in environ:
            return f"{variable}={environ[variable]!r}"
    for name in WORKING_DIRECTORY_PROFILES:
        if (cwd / name).is_file() and environ.get("SKIP_DEFAULT_XML_FILE") != "1":
            return f"{cwd / name}"
    return None


def rmem_max_bytes(path: Path = RMEM_MAX_PATH) -> int | None:
    """The kernel's cap on a socket's receive buffer (``net.core.rmem_max``), or None where it cannot be read."""
    try:
        return int(path.read_text(encoding="ascii").strip())
    except (OSError, ValueError):
        return None


def receive_buffer_warning(rmem_max: int | None, wanted: int = RECEIVE_BUFFER_BYTES) -> str | None:
    """The warning for a kernel that caps the UDP receive buffer below ``wanted``, with the command that fixes it."""
    if rmem_max is None or rmem_max >= wanted:
        return None
    return (f"net.core.rmem_max is {rmem_max} bytes: the kernel caps the node's UDP receive buffer there (the "
            f"shipped Fast DDS profile asks for {wanted}), so best-effort clouds of more than about "
            f"{rmem_max // 1024} KiB can be lost (counted as lost samples in /diagnostics). As root: "
            f"`sudo sysctl -w net.core.rmem_max={wanted}` (to keep it: `echo net.core.rmem_max={wanted} | "
            f"sudo tee /etc/sysctl.d/60-flat-ros.conf`), or publish and subscribe reliably "
            f"(docs/dds.md)")


def apply_shipped_profile(environ: MutableMapping[str, str] | None = None, cwd: Path | None = None,
                          rmem_max: int | None = None) -> DdsSetup:
    """Point Fast DDS at the shipped profile in ``environ`` (default: this process's) unless the user chose one.

    Call before ``rclpy.init``. Under ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (or ``ROS_LOCALHOST_ONLY=1``) the
    localhost profile is used and the range set to ``SYSTEM_DEFAULT``, since rmw_fastrtps adds shared memory to any
    profile under LOCALHOST; with ``ROS_STATIC_PEERS`` set that cannot be emulated and a warning says so.
    ``rmem_max`` defaults to the running kernel's.
    """
    environ = os.environ if environ is None else environ
    cwd = Path.cwd() if cwd is None else cwd
    rmw = environ.get("RMW_IMPLEMENTATION", "") or FAST_DDS_RMWS[0]
    if rmw not in FAST_DDS_RMWS:
        return DdsSetup(None, (f"RMW_IMPLEMENTATION={rmw}: the shipped Fast DDS profile does not apply",))
    chosen = user_profile(environ, cwd)
    if chosen is not None:
        return DdsSetup(None, (f"Fast DDS profile chosen by the user ({chosen}); the shipped one is not applied",))
    localhost = (environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE") == "LOCALHOST"
                 or environ.get("ROS_LOCALHOST_ONLY") == "1")
    warnings = []
    if localhost and environ.get("ROS_STATIC_PEERS"):
        warnings.append("ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST with ROS_STATIC_PEERS: Fast DDS keeps its shared "
                        "memory transport, through which best-effort clouds above 512 KiB from other processes "
                        "are lost; subscribe reliably (docs/dds.md)")
        localhost = False
    profile = find_profile(LOCALHOST_PROFILE if localhost else SHIPPED_PROFILE)
    for variable in PROFILE_VARIABLES:
        environ[variable] = str(profile)
    notes = [f"Fast DDS profile {profile} (UDP only, {RECEIVE_BUFFER_BYTES} byte receive buffer); set "
             f"FASTRTPS_DEFAULT_PROFILES_FILE to use another"]
    if localhost:
        environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
        environ.pop("ROS_LOCALHOST_ONLY", None)
        notes.append("ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST is applied by that profile (discovery on 127.0.0.1)")
    buffer_warning = receive_buffer_warning(rmem_max_bytes() if rmem_max is None else rmem_max)
    if buffer_warning:
        warnings.append(buffer_warning)
    return DdsSetup(profile, tuple(notes), tuple(warnings))
