"""The plant: the vessel model (1)-(7) and its integrator, the LOS geometry (8)-(14),
the paths and the scenarios. Pure maths but for loading scenario files; imports only
`vehicle_sim.base`."""
