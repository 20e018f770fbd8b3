"""The localization service (``stdloc serve``; needs the ``stdloc[serve]`` extra).

:func:`create_app` builds the FastAPI app over loaded maps; :mod:`stdloc.service.inputs`
validates what clients send; :class:`stdloc.client.Client` talks to it.
"""

from stdloc.service.app import ServiceConfig, create_app
from stdloc.service.inputs import InputError

__all__ = ["InputError", "ServiceConfig", "create_app"]
