"""The project's errors: one root, a few kinds; messages name the problem."""

__all__ = [
    'OverlayError', 'CaseError', 'BagError', 'ImageError', 'TrackingError',
    'RegistrationError', 'ConfigError', 'LaunchError',
]


class OverlayError(Exception):
    """Root of every error the product raises on bad input or a failed stage."""


class CaseError(OverlayError):
    """The case file or one of its meshes is missing, malformed or inconsistent."""


class BagError(OverlayError):
    """A bag cannot be read, or lacks what the graph needs."""


class ImageError(OverlayError):
    """An image message cannot be converted (encoding, size, step)."""


class TrackingError(OverlayError):
    """Key points cannot be tracked (bad input to the tracker)."""


class RegistrationError(OverlayError):
    """No pose can be computed for a frame."""


class ConfigError(OverlayError):
    """A parameter or command-line option is out of range."""


class LaunchError(OverlayError):
    """The graph failed while running (a node died, or the replay never finished)."""
