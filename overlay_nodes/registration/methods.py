"""The names of the registration methods (no heavy imports: the launcher checks them)."""

__all__ = ['METHODS', 'SILHOUETTE_METHODS', 'GRAPH_METHODS', 'INLINE_METHODS']

SILHOUETTE_METHODS = ('silhouette', 'lm', 'hybrid')
METHODS = ('pnp',) + SILHOUETTE_METHODS      # single-frame: overlay-register-cases
# In the graph also: PnP on every frame, the hybrid refinement behind it (.async_hybrid).
GRAPH_METHODS = METHODS + ('async_hybrid',)
# The methods whose pose comes in the key points' callback, on every frame.
INLINE_METHODS = ('pnp', 'async_hybrid')
