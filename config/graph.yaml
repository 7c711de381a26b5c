# Parameter overrides for the overlay graph, one section per node name (ROS 2
# parameter-file format: `<node>: ros__parameters: ...`).
#
# Every parameter's default, type and range live in one place, the settings dataclasses
# of overlay_nodes/settings.py (NODE_PARAMETERS names them per node). This file holds
# only what differs from those defaults; today nothing does. overlay-launch passes it to
# each node, then a user's --params file, then the per-run values (bag, case, method,
# output, key-frame stamp). A key that no node declares is refused with one line.
#
# Example:
#   tracker:
#     ros__parameters:
#       fb_threshold_px: 1.0
#   registration:
#     ros__parameters:
#       pnp:
#         ransac_threshold_px: 2.5
#   overlay_launch:          # the launcher itself
#     ros__parameters:
#       restart: never
