# /etc/sunpatrol/onboard.yaml: the onboard service's settings on a companion computer
# (format: docs/onboard.md; the per-UAV parts are in /etc/sunpatrol/uav-<id>.env).
# Relative paths are relative to this file.
scenario: scenario.yaml          # the mission: city, targets, sun, this fleet's UAVs
zenoh:
  config: zenoh.json5            # the unit's --zenoh-config replaces it
  fleet: default
mavlink:
  autopilot_sysid: null          # null: the first autopilot heartbeat on the link
  companion_compid: 191          # MAV_COMP_ID_ONBOARD_COMPUTER
  heartbeat_hz: 1.0
  telemetry_hz: 10.0
  link_timeout_s: 3.0
control:
  setpoint_hz: 10.0
  guided_timeout_s: 3.0          # = the autopilot's GUID_TIMEOUT
mission:
  end_action: rtl
state_dir: state/onboard         # systemd's $STATE_DIRECTORY (StateDirectory=) replaces it
log_level: info
