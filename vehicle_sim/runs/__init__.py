"""The in-process runners (`asv-run`, batches) and their figures: composers that step the
plant and the autopilot's kernels in one compiled loop."""
