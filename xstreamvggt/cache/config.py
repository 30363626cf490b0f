"""Re-export of `xstreamvggt_client.cache_config` (its home since the client became its own
torch-free distribution; see docs/client.md, "Packaging"): the same module object."""

import sys

import xstreamvggt_client.cache_config as _module
from xstreamvggt_client.cache_config import *  # noqa: F403  (the names, for type checkers)

sys.modules[__name__] = _module
