"""Per-vessel autopilot: the NN-DSC formation controller, the leader's guidance, and its process."""
