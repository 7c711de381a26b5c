"""2D-3D registration of the patient model to endoscope frames."""
from .frames import FrameResult, PnPRegistrar, RegistrationState
from .pnp import PnPResult, PnPSettings, solve_pnp

__all__ = ['FrameResult', 'PnPRegistrar', 'RegistrationState', 'PnPResult', 'PnPSettings',
           'solve_pnp']
