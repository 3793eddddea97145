"""The orthosis's serial line (docs/serial-protocol.md): the frames both ends speak and the
serial ports they travel on. Shared by the gateway (reads), the motor bridge (writes) and the
device emulator (the firmware's side)."""
