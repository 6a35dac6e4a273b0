"""The Zenoh endpoint every default names: loopback only, the documented port.

Its own module, free of pydantic and zenoh, so the command line can name it while it
builds its parser (`piezo-ilc --version` starts without importing either).
"""

from __future__ import annotations

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
