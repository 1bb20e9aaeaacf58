"""Byte-level emulators of the rig's instruments, for tests and rehearsals.

Each speaks its instrument's real bytes on a pty pair (balance) or a loopback TCP socket
(127.0.0.1 only; SCPI instruments), with seeded noise and fault injection. Coupled to a
SimWorld they report the simulated collector mass and the plant's acceleration.
"""
