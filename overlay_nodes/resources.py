"""Where the package's data lives: installed under ``<prefix>/share`` or in the source tree."""
from __future__ import annotations

import sys
from pathlib import Path

__all__ = ['config_dir', 'msg_dir', 'source_root']


def source_root() -> Path:
    """The repository root when running from a source checkout."""
    return Path(__file__).resolve().parents[1]


def _first_existing(*candidates: Path) -> Path:
    for path in candidates:
        if path.is_dir():
            return path
    return candidates[-1]


def config_dir() -> Path:
    """Folder of the default parameter files and the DDS profile."""
    return _first_existing(source_root() / 'config',
                           Path(sys.prefix) / 'share' / 'overlay_nodes' / 'config')


def msg_dir() -> Path:
    """Folder of the project's ``.msg`` definitions (``overlay_msgs``)."""
    return _first_existing(source_root() / 'msg_defs' / 'msg',
                           Path(sys.prefix) / 'share' / 'overlay_msgs' / 'msg')
