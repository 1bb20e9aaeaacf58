"""Instrument drivers: a thin transport on ``serial.serial_for_url`` and one module per wire
protocol (MT-SICS balance, SCPI signal generator, SCPI digitizer), with byte-level emulators
of each in ``labflux.drivers.emulators``."""

from labflux.tree import refuse_other_tree

refuse_other_tree(__name__, __file__)  # this drivers/ must be the one of labflux's own tree
