"""Re-export of `xstreamvggt_client.v1.wire` (its home since the client became its own torch-free
distribution; see docs/client.md, "Packaging"): the same module object, private names included."""

import sys

import xstreamvggt_client.v1.wire as _module
from xstreamvggt_client.v1.wire import *  # noqa: F403  (the names, for type checkers)

sys.modules[__name__] = _module
