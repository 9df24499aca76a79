# sunpatrol onboard: service config for the reference scenario in SITL (docs/onboard.md).
#   sunpatrol vehicle --id 1 --scenario config/scenarios/reference-2uav.yaml --mavlink udpout:127.0.0.1:14551
#   sunpatrol targets --scenario config/scenarios/reference-2uav.yaml --zenoh-config config/zenoh/sitl-peer.json5
#   sunpatrol onboard --config config/onboard.yaml --uav-id 1 --mavlink udpin:127.0.0.1:14551
# Paths are relative to this file (state_dir: to the working directory; $STATE_DIRECTORY wins).
scenario: scenarios/reference-2uav.yaml
zenoh:
  config: zenoh/sitl-peer.json5
  fleet: default
mavlink:
  autopilot_sysid: null      # null: the first autopilot heartbeat (the emulator: UAV id + 1)
  companion_compid: 191      # MAV_COMP_ID_ONBOARD_COMPUTER
  heartbeat_hz: 1.0
  telemetry_hz: 10.0
  link_timeout_s: 3.0
  command_timeout_s: 0.5
  command_retries: 3
control:
  setpoint_hz: 10.0
  guided_timeout_s: 3.0      # = the autopilot's GUID_TIMEOUT
mission:
  end_s: null                # null: the scenario's T
  end_action: rtl            # hold | rtl | land
state_dir: state/onboard
log_level: info
