"""Re-export of `xstreamvggt_client.images` (its home since the client became its own torch-free
distribution; see docs/client.md, "Packaging"): the same module object, private names included."""

import sys

import xstreamvggt_client.images as _module
from xstreamvggt_client.images import *  # noqa: F403  (the names, for type checkers)

sys.modules[__name__] = _module
