"""Instrument drivers: a thin transport on ``serial.serial_for_url`` and one module per wire
protocol (MT-SICS balance, SCPI signal generator, SCPI digitizer), with byte-level emulators
of each in ``labflux.drivers.emulators``."""
