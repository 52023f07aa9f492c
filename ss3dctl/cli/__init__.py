"""The ``ss3dctl`` command line: one thin function per step over the library.

click is imported only in this package, and library modules are imported inside each command so that
``ss3dctl --help`` starts fast (no numba, torch or pyarrow at start-up). ``base`` holds the ``main``
group and the shared parts; ``data``, ``detector``, ``external`` and ``loop`` register their commands on it.
"""

from ss3dctl.cli import data, detector, external, loop  # noqa: F401  (registers the commands)
from ss3dctl.cli.base import ConfigDefault, main

__all__ = ["ConfigDefault", "main"]
