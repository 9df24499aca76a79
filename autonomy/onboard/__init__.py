"""The onboard autonomy service of one UAV (`sunpatrol onboard`, docs/onboard.md): MAVLink to
its autopilot, fleet state over the zenoh bus, Alg. 3 through `autonomy.navigator`."""
