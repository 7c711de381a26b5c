"""The console display: the newest overlay frame and the registration state, on a web page."""
from .state import ConsoleState
from .web import make_app

__all__ = ['ConsoleState', 'make_app']
