"""Vessel dynamics, scenarios and the simulator processes of the ASV formation SITL stack."""
