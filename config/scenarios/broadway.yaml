# A real city block: 67 OpenStreetMap buildings around Broadway and E 19th-21st St, New York
# (config/data/broadway-nyc.geojson, (c) OpenStreetMap contributors, ODbL). Hand-written, not
# generated: the target routes follow the street centre lines, Broadway (x = -6 + 0.2 y) and
# the cross streets at 30 deg south of east, found from the gaps between the footprints; every
# leg keeps >= 5 m from the buildings. The sun is computed (10:00 EDT, midsummer) and moves.
# Format: docs/scenario.md.
name: broadway
origin: {lat_deg: 40.73815, lon_deg: -73.98997, alt_m: 10.0}
area: {east_min_m: -140.0, east_max_m: 140.0, north_min_m: -165.0, north_max_m: 165.0}
altitude_m: 40.0            # above the 5-40 m buildings, below the 12 towers that reach 84 m
duration_s: 600.0
seed: 7
sun:
  start_utc: "2024-06-21T14:00:00Z"
  varying: true
  update_period_s: 60.0
buildings_geojson:
  file: ../data/broadway-nyc.geojson
  default_height_m: 10.0
  level_height_m: 3.0
uavs:
  - id: 0
    start: {east_m: 1.45, north_m: 37.27, heading_deg: 78.7}   # on Broadway, facing north
    max_speed_m_s: 10.0
    max_yaw_rate_rad_s: 0.5
    footprint_radius_m: 30.0
    battery_capacity_wh: 15.0
targets:
  - id: 0                   # Broadway, up and down at 4 m/s
    waypoints:
      - [0.0, -39.0, -165.0]
      - [84.13, 27.0, 165.0]
      - [168.27, -39.0, -165.0]
      - [252.4, 27.0, 165.0]
      - [336.54, -39.0, -165.0]
      - [420.67, 27.0, 165.0]
      - [504.8, -39.0, -165.0]
      - [588.94, 27.0, 165.0]
  - id: 1                   # the northern cross street, end to end at 3 m/s
    waypoints:
      - [0.0, -140.0, 118.93]
      - [107.77, 140.0, -42.72]
      - [215.54, -140.0, 118.93]
      - [323.32, 140.0, -42.72]
      - [431.09, -140.0, 118.93]
      - [538.86, 140.0, -42.72]
  - id: 2                   # cross street east, Broadway north, a detour east, back: 3.5 m/s
    waypoints:
      - [0.0, 140.0, -128.17]
      - [50.76, -13.87, -39.34]
      - [96.01, 17.19, 115.94]
      - [136.52, 140.0, 45.03]
      - [177.04, 17.19, 115.94]
      - [222.28, -13.87, -39.34]
      - [273.05, 140.0, -128.17]
      - [323.81, -13.87, -39.34]
      - [369.05, 17.19, 115.94]
      - [409.57, 140.0, 45.03]
      - [450.09, 17.19, 115.94]
      - [495.33, -13.87, -39.34]
      - [546.09, 140.0, -128.17]
      - [596.86, -13.87, -39.34]
  - id: 3                   # the south-west streets and lower Broadway at 2.5 m/s
    waypoints:
      - [0.0, -140.0, -53.12]
      - [51.09, -29.39, -116.97]
      - [70.68, -39.0, -165.0]
      - [90.27, -29.39, -116.97]
      - [121.94, -13.87, -39.34]
      - [180.2, -140.0, 33.49]
      - [238.45, -13.87, -39.34]
      - [270.12, -29.39, -116.97]
      - [321.21, -140.0, -53.12]
      - [372.3, -29.39, -116.97]
      - [391.89, -39.0, -165.0]
      - [411.48, -29.39, -116.97]
      - [443.15, -13.87, -39.34]
      - [501.41, -140.0, 33.49]
      - [559.67, -13.87, -39.34]
