"""Outputs of a run: metrics, CSV/JSON files, the Rerun recording (the only module that
imports rerun), the viewer process and the rerun CLI."""
