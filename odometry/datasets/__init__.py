"""Sequence readers behind a registry keyed by URI scheme.

``open_sequence("kitti:/data/kitti?seq=00")`` picks the reader registered for ``kitti``. A URI is
``scheme:path?key=value&key=value``; a bare path with no scheme is opened by `detect_scheme`.
Readers are imported only when their scheme is used, so optional dependencies (rosbags) are needed only
by those who use them. Each reader module documents its layout and options:

- ``kitti:`` `odometry.datasets.kitti`, ``folder:`` `odometry.datasets.folder` (PCD, PLY, bin, npy/npz),
  ``nclt:`` `odometry.datasets.nclt`, ``arvc:`` `odometry.datasets.arvc`, ``pnv:``/``oxford:``
  `odometry.datasets.oxford`, ``usyd:`` `odometry.datasets.usyd`, ``rosbag:`` `odometry.datasets.rosbag`,
  ``sim:`` the simulator (`odometry.sim`).

Options every file reader takes: ``nonfinite=drop|raise`` (NaN/inf points dropped with a
`odometry.frame.NonFinitePointsWarning` that counts them, or a `NonFiniteError`) and ``sensor=NAME``.
Each reader module lists the options it takes in ``OPTIONS``: any other key, or a key given twice, is a
`ConfigError` when the sequence is opened (a misspelt ``sensr=vlp16`` would otherwise be ignored).

Frame stamps are checked when a sequence is opened: they must be finite and strictly increasing, and an
equal, earlier or non-numeric stamp is an error naming the file and its line (or the frame and its file);
see each reader for where its stamps come from.
"""

from __future__ import annotations

import difflib
import importlib
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import parse_qsl

from odometry.base.errors import ConfigError, UnknownSchemeError
from odometry.frame import Sequence

#: scheme -> "module:factory"; each factory takes a `SequenceURI` and returns a `Sequence`.
READERS: dict[str, str] = {
    "kitti": "odometry.datasets.kitti:open_kitti",
    "folder": "odometry.datasets.folder:open_folder",
    "nclt": "odometry.datasets.nclt:open_nclt",
    "arvc": "odometry.datasets.arvc:open_arvc",
    "pnv": "odometry.datasets.oxford:open_pnv",
    "oxford": "odometry.datasets.oxford:open_pnv",
    "usyd": "odometry.datasets.usyd:open_usyd",
    "rosbag": "odometry.datasets.rosbag:open_rosbag",
    "sim": "odometry.sim:open_sim",
}


@dataclass(frozen=True)
class SequenceURI:
    """A parsed sequence URI: ``scheme``, ``path`` and the ``?key=value`` options."""

    scheme: str
    path: str
    options: dict[str, str] = field(default_factory=dict)
    text: str = ""

    def option(self, key: str, default: str | None = None) -> str | None:
        return self.options.get(key, default)


def parse_uri(uri: str) -> SequenceURI:
    text = str(uri)
    head, _, query = text.partition("?")
    scheme, sep, path = head.partition(":")
    if not sep or len(scheme) < 2 or "/" in scheme or "\\" in scheme:
        # A bare path (a one-letter "scheme" would be a Windows drive letter).
        scheme, path = detect_scheme(Path(head)), head
    pairs = parse_qsl(query, keep_blank_values=True)
    options = dict(pairs)
    if len(options) != len(pairs):
        twice = sorted({key for key, _ in pairs if [k for k, _ in pairs].count(key) > 1})
        raise ConfigError(f"option(s) {', '.join(twice)} given more than once in {text!r}")
    return SequenceURI(scheme=scheme.lower(), path=path, options=options, text=text)


def detect_scheme(path: Path) -> str:
    """Guess the reader of a bare path from what is on disk (the folder reader when nothing else fits)."""
    if path.suffix in {".bag", ".mcap", ".db3"} or (path / "metadata.yaml").is_file():
        return "rosbag"
    if (path / "sequences").is_dir() or (path / "velodyne").is_dir():
        return "kitti"
    if (path / "velodyne_sync").is_dir():
        return "nclt"
    if (path / "robot0" / "lidar").is_dir():
        return "arvc"
    if (path / "pointclouds_with_locations_5m").is_dir():
        return "usyd"
    if any(path.glob("pointcloud_locations_*.csv")):
        return "pnv"
    return "folder"


def open_sequence(uri: str) -> Sequence:
    """Open a recording by URI (see the module docstring); raises `UnknownSchemeError` for a bad scheme."""
    parsed = parse_uri(uri)
    target = READERS.get(parsed.scheme)
    if target is None:
        known = ", ".join(sorted(READERS))
        raise UnknownSchemeError(f"unknown sequence scheme {parsed.scheme!r} in {uri!r}; known schemes: {known}")
    module_name, _, factory = target.partition(":")
    module = importlib.import_module(module_name)
    check_options(parsed, module.OPTIONS)
    sequence = getattr(module, factory)(parsed)
    sequence.uri = parsed.text
    sequence.scheme = parsed.scheme
    return sequence


def check_options(uri: SequenceURI, allowed: frozenset[str]) -> None:
    """A `ConfigError` for an option the reader does not take, with the closest one it does take."""
    unknown = sorted(set(uri.options) - allowed)
    if not unknown:
        return
    hints = []
    for key in unknown:
        close = difflib.get_close_matches(key, allowed, 1)
        hints.append(f"{key} (did you mean {close[0]}?)" if close else key)
    raise ConfigError(
        f"{uri.scheme}: does not take option(s) {', '.join(hints)} in {uri.text!r}; "
        f"it takes {', '.join(sorted(allowed))}"
    )


__all__ = ["READERS", "SequenceURI", "check_options", "detect_scheme", "open_sequence", "parse_uri"]
