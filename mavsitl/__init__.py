"""mavsitl: a MAVLink software-in-the-loop simulator for multicopters.

Nothing is done at import time; see :mod:`mavsitl.cli` for the entry points.
"""

__version__ = "0.1.0"
