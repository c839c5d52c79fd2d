"""The SITL processes: the simulator (`asv-sim`, its link) and the launcher (`asv-sitl`,
the composer that starts the simulator, the autopilots and the ground station)."""
