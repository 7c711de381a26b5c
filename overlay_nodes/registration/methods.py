"""The names of the registration methods (no heavy imports: the launcher checks them)."""

__all__ = ['METHODS', 'SILHOUETTE_METHODS']

SILHOUETTE_METHODS = ('silhouette', 'lm', 'hybrid')
METHODS = ('pnp',) + SILHOUETTE_METHODS
