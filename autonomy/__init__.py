"""sunpatrol autonomy: the paper's model and algorithms (pure) and the onboard service.

Frames: local east/north metres around the scenario's geographic origin (x = east, y = north),
heading counter-clockwise from east as in the paper's eq. 1. MAVLink's NED frame and yaw
(clockwise from north) appear only in the MAVLink codec modules.
"""
