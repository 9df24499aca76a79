"""The shared SITL clock, re-exported where the emulators have always imported it from: the
class is `autonomy.clock.SimClock`, in the core, so the onboard service can use it without
importing the emulator's package."""

from autonomy.clock import SimClock

__all__ = ["SimClock"]
