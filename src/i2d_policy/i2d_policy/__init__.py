"""Planners: the diffusion policy actor (DPA) and a rule-based lane-keeping/lane-changing baseline planner, with the shared action discretisation."""
