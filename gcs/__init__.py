"""Ground station for the formation's autopilots (MAVLink over UDP): see issue 4."""
