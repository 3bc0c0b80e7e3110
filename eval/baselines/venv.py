"""The baselines' own virtual environment, created on first use."""

from __future__ import annotations

import ctypes.util
import os
import subprocess
import sys
from pathlib import Path

from eval.baselines.common import BaselineUnavailable

#: Where the environment lives (override with LOOPCLOSURE_BASELINES_VENV).
DEFAULT_VENV = Path.home() / ".cache" / "loopclosure" / "baselines-venv"

#: What it holds: the versions the comparison is pinned to (kiss-slam 0.0.2 resolves map_closures 2.2.0; the
#: pairing works except for ``--refuse-scans``, which calls ``align_map_to_local_ground`` that 2.1.0 removed and
#: the runner does not use). kiss-slam imports pillow and matplotlib at run time without declaring them.
PACKAGES: tuple[str, ...] = (
    "kiss-slam==0.0.2",
    "map_closures==2.2.0",
    "numpy<2.3",
    "open3d>=0.19",
    "pillow",
    "matplotlib",
)

#: The project's pip constraints (keeps torch on the local CPU build should anything pull it).
CONSTRAINTS = Path(__file__).resolve().parents[2] / "constraints.txt"

#: Written into the environment after a successful install: the `PACKAGES` it holds.
STAMP = "loopclosure-packages.txt"

#: The commands each runner calls, checked after installation.
TOOLS: tuple[str, ...] = ("kiss_slam_pipeline", "map_closure_pipeline")


def venv_dir() -> Path:
    return Path(os.environ.get("LOOPCLOSURE_BASELINES_VENV", DEFAULT_VENV)).expanduser()


def tool(name: str, create: bool = True) -> Path:
    """Path of ``name`` in the environment, creating the environment first when ``create``."""
    path = venv_dir() / "bin" / name
    if not (path.is_file() and is_current()):
        if not create:
            state = "is not installed" if not path.is_file() else "was installed for other packages"
            raise BaselineUnavailable(f"{name} {state} in {venv_dir()} (run with --create-venv)")
        ensure_venv()
    if not path.is_file():
        raise BaselineUnavailable(f"{name} is missing from {venv_dir()} after installing {', '.join(PACKAGES)}")
    return path


def is_current() -> bool:
    """Whether the environment was built for the current `PACKAGES` (an older one may lack pillow, say)."""
    stamp = venv_dir() / STAMP
    return stamp.is_file() and stamp.read_text().split() == list(PACKAGES)


def check_system_libraries() -> None:
    # open3d loads libusb-1.0 at import; without it every baseline dies with an ImportError.
    if ctypes.util.find_library("usb-1.0") is None:
        raise BaselineUnavailable(
            "open3d needs the system library libusb-1.0 (Debian/Ubuntu: apt-get install libusb-1.0-0)"
        )


def ensure_venv() -> Path:
    """Create the environment and install `PACKAGES` (minutes, ~1 GB with open3d); idempotent."""
    check_system_libraries()
    root = venv_dir()
    python = root / "bin" / "python"
    try:
        if not python.is_file():
            root.parent.mkdir(parents=True, exist_ok=True)
            subprocess.run([sys.executable, "-m", "venv", str(root)], check=True, capture_output=True, text=True)
        constraints = ["-c", str(CONSTRAINTS)] if CONSTRAINTS.is_file() else []
        subprocess.run(
            [str(python), "-m", "pip", "install", "--quiet", *constraints, *PACKAGES],
            check=True,
            capture_output=True,
            text=True,
        )
    except subprocess.CalledProcessError as err:
        tail = "\n".join((err.stdout + err.stderr).strip().splitlines()[-10:])
        raise BaselineUnavailable(f"could not build the baselines environment in {root}:\n{tail}") from None
    except OSError as err:
        raise BaselineUnavailable(f"could not build the baselines environment in {root}: {err}") from None
    (root / STAMP).write_text("\n".join(PACKAGES) + "\n")
    return root
