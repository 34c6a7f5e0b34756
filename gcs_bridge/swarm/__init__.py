"""Swarm placement: worker processes on this machine, or Ray actors across machines."""
