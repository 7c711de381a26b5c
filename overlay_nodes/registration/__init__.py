"""2D-3D registration of the patient model to endoscope frames."""
from .frames import FrameResult, PnPRegistrar, RegistrationState, SilhouetteRegistrar
from .pnp import PnPResult, PnPSettings, solve_pnp

__all__ = ['FrameResult', 'PnPRegistrar', 'SilhouetteRegistrar', 'RegistrationState',
           'PnPResult', 'PnPSettings', 'solve_pnp']
