"""SITL side: emulated ArduCopter-like autopilot over MAVLink, ground-target emulator, sim clock."""
