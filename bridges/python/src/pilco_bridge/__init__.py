"""pilco_bridge: plants for PILCO Lab in Python, over Zenoh, JSON on the wire.

See docs/protocol.md in the repository for the protocol, and README.md
beside this package for a robot bridge in a few lines.
"""

from .experiment import Cost, FieldError, PlantView, load_view
from .plant import Plant, PlantError, PlantNode, Stats, Timing, client_config
from .wire import Keys, WireError

__all__ = [
    "Cost",
    "FieldError",
    "Keys",
    "Plant",
    "PlantError",
    "PlantNode",
    "PlantView",
    "Stats",
    "Timing",
    "WireError",
    "client_config",
    "load_view",
]
