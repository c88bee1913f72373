"""The topside: FastAPI server, dashboard, viser viewer, store, remapping and the Zenoh link.

Runs on the operator's laptop. Never imports :mod:`onboard` (ARCHITECTURE.md):
the two sides only share the Zenoh messages of :mod:`tagdock.messages`.
"""
