"""Fleet side: zenoh bus, SITL fleet launcher, recorder, mission report, and the CLI."""
