"""Runners of the MEDOR graph: medor-graph, medor-record, medor-replay (DESIGN.md section 1)."""
