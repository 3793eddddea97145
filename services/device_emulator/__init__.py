"""The device emulator: an orthosis and its microcontroller, worn by the simulated subject,
on a pseudo-terminal (docs/serial-protocol.md)."""
