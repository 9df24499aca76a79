"""Files `sunpatrol sim` needs when installed without the repository (package data): the
embedded reference scenario (a copy of config/scenarios/reference-2uav.yaml) and the SITL
zenoh peer configuration (a copy of config/zenoh/sitl-peer.json5). Tests keep the copies equal
to the originals."""
