"""tagdock: AprilTag mapping and localization for underwater vehicles.

The ``tagdock`` package is the pure core: numpy in, numpy out, no network,
threads or global state. ``onboard`` and ``topside`` are the two processes
built around it.
"""

__version__ = "0.1.0"
