"""`python -m xstreamvggt_client` = the `xstreamvggt-client` command."""

import sys

from xstreamvggt_client.cli import main

sys.exit(main())
