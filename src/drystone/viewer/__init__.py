"""The web viewer of the wall, the search, the solutions, the inventory and the terrain."""

from drystone.viewer.server import ViewerServer, run, serve
from drystone.viewer.state import ViewerConfig

__all__ = ["ViewerConfig", "ViewerServer", "run", "serve"]
