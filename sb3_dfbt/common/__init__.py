"""Machinery shared by the delayed-RL algorithms (DFBT-SAC, BPQL)."""
