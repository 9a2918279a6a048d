"""Planners: OT-MPC, view planner, SL-MPC, PAMPC, and their shared CasADi models."""
