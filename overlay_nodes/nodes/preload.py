"""Start-up work that every node does, done once in the launcher's fork server.

The fork server (:mod:`overlay_nodes.launcher.prefork`) imports this module after the nodes'
modules, so every node forked from it, first or restarted, inherits the result instead of
redoing it:

- the rosbags typestore and the image (de)serializers it generates
  (:func:`~overlay_nodes.nodes.common.warm_up_serializers`);
- rclpy's C type support of every message and service class the node modules use, which
  rclpy otherwise loads on a type's first publisher or subscription;
- :mod:`inspect`'s index of the loaded modules. rclpy's logger looks up the source file of
  the calling frame on every call, and the first lookup in a process indexes every loaded
  module, which is slow with the nodes' imports.

It roughly halves a restarted tracker's time from fork to ``ready`` (the figures are in
the commit that added it).

Nothing here starts a thread or opens a DDS participant: the fork server must stay safe
to fork.
"""
from __future__ import annotations

import inspect
import sys

from rclpy.type_support import check_for_type_support

from ..launcher.prefork import die_with_parent
from .common import warm_up_serializers

__all__ = ['preload']


def _interface_classes():
    """The rclpy message and service classes named in the node modules loaded so far."""
    seen = set()
    for name, module in list(sys.modules.items()):
        if not name.startswith(__package__ + '.') or module is None:
            continue
        for obj in vars(module).values():
            if isinstance(obj, type) and hasattr(type(obj), '_TYPE_SUPPORT') \
                    and obj not in seen:
                seen.add(obj)
                yield obj


def preload() -> None:
    die_with_parent()       # the fork server ends with the launcher, and its nodes after it
    warm_up_serializers()
    for cls in _interface_classes():
        check_for_type_support(cls)
    inspect.getframeinfo(sys._getframe())      # indexes every module loaded by now


preload()
